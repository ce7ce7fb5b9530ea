"""/api/bundles: import a results bundle as read-only sweeps, list the imported ones, remove one.

The bundle file is the request's body itself (``Content-Type: application/zip`` or
``application/octet-stream``), e.g.
``curl -H "Authorization: Bearer $TOKEN" --data-binary @results.condt.zip .../api/bundles``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request
from starlette.concurrency import run_in_threadpool

from service.api.deps import SessionDep, TokenDep
from service.api.schemas.bundles import BundleRow
from service.api.schemas.common import Problem
from service.bundles import format, store

router = APIRouter(prefix="/bundles", tags=["bundles"])
BundleId = Annotated[int, Path(ge=1, le=2**31 - 1, description="a bundle id")]
NOT_FOUND = {404: {"model": Problem, "description": "no such bundle"}}
AUTH = {401: {"model": Problem, "description": "a bearer token is required (CONDT_API_TOKEN)"}}
REFUSED = {400: {"model": Problem, "description": "not a bundle, truncated, or damaged (checksum)"},
           409: {"model": Problem, "description": "its sweeps are here already"},
           413: {"model": Problem, "description": "larger than a bundle may be"},
           415: {"model": Problem, "description": "a multipart form instead of the file as the body"},
           422: {"model": Problem, "description": "a format version or a config this version cannot read"}}
BODY = {"requestBody": {"required": True, "description": "the bundle file (`condt results export`) as "
                        "the body itself, any content type but a multipart form (application/zip, "
                        "application/octet-stream)",
                        "content": {"application/octet-stream": {"schema": {"type": "string",
                                                                            "format": "binary"}}}}}


async def _body(request: Request) -> bytes:
    """The request's body, refused (413) as soon as it is longer than a bundle may be."""
    if request.headers.get("content-type", "").startswith("multipart/"):
        raise HTTPException(415, "send the bundle file itself as the body (Content-Type: application/zip, "
                            "e.g. curl --data-binary @FILE), not a multipart form")
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > format.MAX_FILE_BYTES:
        raise HTTPException(413, f"the body is {int(declared):,} bytes, more than the "
                            f"{format.MAX_FILE_BYTES:,} a bundle may have")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > format.MAX_FILE_BYTES:
            raise HTTPException(413, f"the body is more than the {format.MAX_FILE_BYTES:,} bytes a "
                                "bundle may have")
        chunks.append(chunk)
    return b"".join(chunks)


@router.post("", status_code=201, response_model=BundleRow, dependencies=[TokenDep],
             responses=AUTH | REFUSED, openapi_extra=BODY,
             summary="Import a results bundle: its sweeps become read-only sweeps here")
async def import_bundle(request: Request, session: SessionDep) -> dict:
    data = await _body(request)
    try:
        created = await run_in_threadpool(store.import_bundle, session, data)
    except format.BundleError as exc:
        raise HTTPException(exc.status, f"bundle refused, nothing was imported: {exc}") from None
    request.app.state.status_cache.clear()  # after the commit: no poller caches the state before
    return created


@router.get("", response_model=list[BundleRow], summary="The imported bundles, newest first")
def list_bundles(session: SessionDep) -> list[dict]:
    return store.list_bundles(session)


@router.get("/{bundle_id}", response_model=BundleRow, responses=NOT_FOUND, summary="One imported bundle")
def get_bundle(bundle_id: BundleId, session: SessionDep) -> dict:
    bundle = store.get_bundle(session, bundle_id)
    if bundle is None:
        raise HTTPException(404, f"bundle {bundle_id} does not exist")
    return bundle


@router.delete("/{bundle_id}", response_model=BundleRow, dependencies=[TokenDep], responses=NOT_FOUND | AUTH,
               summary="Remove an imported bundle: its sweeps, runs and histories")
def remove_bundle(bundle_id: BundleId, session: SessionDep, request: Request) -> dict:
    removed = store.remove_bundle(session, bundle_id)
    request.app.state.status_cache.clear()
    return removed
