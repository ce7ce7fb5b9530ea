"""GET /api/sweeps/{id} for many pollers: one rendered body per change, ETags and 304s, gzip.

A sweep's status is rendered at most once per `CONDT_STATUS_CACHE_S` window whoever asks
(`service.api.cache.StatusCache`), and the bytes carry an ETag, a digest of the JSON. A client
that sends the tag back (`If-None-Match`) while the status is unchanged gets `304 Not Modified`
with no body; browsers do that by themselves for a response marked `Cache-Control: no-cache`.
A client that accepts gzip gets the body gzipped (compressed once per render, not per request).
A request that finds the status in the cache opens no database session, and is answered by
`CachedStatusFastPath` before the app's own middlewares and routing.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from fastapi import FastAPI, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.cache import Rendered
from service.auth import presented_token, token_matches
from service.core.config import get_settings

GZIP_SUFFIX = "-gzip"  # the gzip encoding's tag: the identity tag with this appended
NOT_MODIFIED = {304: {"description": "unchanged since the ETag sent in If-None-Match (no body)"}}


def etag(rendered: Rendered, gzipped: bool) -> str:
    return f'"{rendered.tag}{GZIP_SUFFIX if gzipped else ""}"'


def matches(if_none_match: str | None, rendered: Rendered) -> bool:
    """Whether an If-None-Match header names this status, in either encoding (RFC 9110's weak
    comparison: the tags of one JSON in two encodings name the same content)."""
    if not if_none_match:
        return False
    for candidate in if_none_match.split(","):
        tag = candidate.strip()
        if tag == "*":
            return True
        tag = tag.removeprefix("W/").strip('"').removesuffix(GZIP_SUFFIX)
        if tag == rendered.tag:
            return True
    return False


def accepts_gzip(accept_encoding: str | None) -> bool:
    """`gzip` listed in Accept-Encoding and not refused with q=0."""
    for part in (accept_encoding or "").split(","):
        coding, *params = (p.strip() for p in part.split(";"))
        if coding.lower() in ("gzip", "x-gzip"):
            for param in params:
                if param.startswith("q="):
                    try:
                        return float(param[2:]) > 0
                    except ValueError:
                        return False
            return True
    return False


async def current(request: Request, sweep_id: int,
                  render: Callable[[Session, int], bytes]) -> Rendered:
    """The sweep's status from the cache, or rendered now by `render(session, sweep_id)` (in a
    worker thread; one render at a time per sweep, the other requests wait for its bytes)."""
    cache = request.app.state.status_cache
    rendered = cache.get(sweep_id)
    if rendered is not None:
        return rendered
    async with cache.render_lock(sweep_id):
        rendered = cache.get(sweep_id)  # rendered meanwhile by the request we waited for
        if rendered is None:
            generation = cache.generation
            session = request.app.state.db.sessions()  # opened and closed on the event loop
            try:
                # the digest and the gzip off the event loop too
                rendered = await run_in_threadpool(lambda: Rendered(render(session, sweep_id)))
            finally:
                session.close()
            cache.put(sweep_id, rendered, generation)
    return rendered


def respond(rendered: Rendered, if_none_match: str | None, accept_encoding: str | None) -> Response:
    """200 with the JSON (gzipped where accepted), or 304 when If-None-Match names it."""
    gzipped = accepts_gzip(accept_encoding)
    headers = {"ETag": etag(rendered, gzipped), "Cache-Control": "no-cache", "Vary": "Accept-Encoding"}
    if matches(if_none_match, rendered):
        return Response(status_code=304, headers=headers)
    if gzipped:
        headers["Content-Encoding"] = "gzip"
    return Response(rendered.gzipped if gzipped else rendered.body, media_type="application/json",
                    headers=headers)


async def status_response(request: Request, sweep_id: int,
                          render: Callable[[Session, int], bytes]) -> Response:
    """The route's answer: from the cache, or rendered now."""
    rendered = await current(request, sweep_id, render)
    return respond(rendered, request.headers.get("if-none-match"), request.headers.get("accept-encoding"))


STATUS_PATH = re.compile(r"/api/sweeps/([1-9][0-9]{0,9})")


class CachedStatusFastPath:
    """ASGI middleware: a GET of /api/sweeps/{id} whose status is in the cache is answered here,
    before the framework's middlewares, routing and dependencies, which cost nearly as much CPU
    as the rest of the request (HTTP parsing and the socket) together. Every other request, a
    status not in the cache, and a request that needs a token it lacks (CONDT_PROTECT_READS) go
    on to the app unchanged; the route answers them, with the same headers and bytes."""

    def __init__(self, app: ASGIApp, owner: FastAPI) -> None:
        self.app = app
        self.owner = owner  # whose `state.status_cache` holds the statuses

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and (
                match := STATUS_PATH.fullmatch(scope["path"])):
            rendered = self.owner.state.status_cache.get(int(match.group(1)))
            if rendered is not None and self._may_read(scope):
                headers = Headers(scope=scope)
                response = respond(rendered, headers.get("if-none-match"), headers.get("accept-encoding"))
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)

    @staticmethod
    def _may_read(scope: Scope) -> bool:
        settings = get_settings()
        return not settings.protect_reads or token_matches(presented_token(Request(scope)), settings)


def install(app: FastAPI) -> None:
    """Put the fast path in front of `app`'s own middlewares."""
    app.add_middleware(CachedStatusFastPath, owner=app)
