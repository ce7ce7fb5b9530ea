"""GET /api/sweeps/{id} for many pollers: one rendered body per change, ETags and 304s, gzip.

A sweep's status is rendered at most once per `CONDT_STATUS_CACHE_S` window whoever asks
(`service.api.cache.StatusCache`), and the bytes carry an ETag, a digest of the JSON. A client
that sends the tag back (`If-None-Match`) while the status is unchanged gets `304 Not Modified`
with no body; browsers do that by themselves for a response marked `Cache-Control: no-cache`.
A client that accepts gzip gets the body gzipped (compressed once per render, not per request).
A request that finds the status in the cache opens no database session at all.
"""

from __future__ import annotations

from collections.abc import Callable

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from service.api.cache import Rendered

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
                rendered = Rendered(await run_in_threadpool(render, session, sweep_id))
            finally:
                session.close()
            cache.put(sweep_id, rendered, generation)
    return rendered


async def status_response(request: Request, sweep_id: int,
                          render: Callable[[Session, int], bytes]) -> Response:
    """200 with the JSON (gzipped where accepted), or 304 when If-None-Match names it."""
    rendered = await current(request, sweep_id, render)
    gzipped = accepts_gzip(request.headers.get("accept-encoding"))
    headers = {"ETag": etag(rendered, gzipped), "Cache-Control": "no-cache", "Vary": "Accept-Encoding"}
    if matches(request.headers.get("if-none-match"), rendered):
        return Response(status_code=304, headers=headers)
    if gzipped:
        headers["Content-Encoding"] = "gzip"
    return Response(rendered.gzipped if gzipped else rendered.body, media_type="application/json",
                    headers=headers)
