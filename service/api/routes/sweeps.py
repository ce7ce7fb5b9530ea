"""/api/sweeps: submit a grid, list, inspect and cancel sweeps."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.responses import JSONResponse

from service import sweeps
from service.api import status_feed
from service.api.deps import SessionDep, TokenDep
from service.api.schemas.common import Problem
from service.api.schemas.requests import SweepCreate
from service.api.schemas.sweeps import SearchResults, SweepCreated, SweepDetail, SweepRow
from service.estimate import SweepEstimate, estimate_sweep
from service.search import runs as search_runs

router = APIRouter(prefix="/sweeps", tags=["sweeps"])
SweepId = Annotated[int, Path(ge=1, le=2**31 - 1, description="a sweep id")]
NOT_FOUND = {404: {"model": Problem, "description": "no such sweep"}}
AUTH = {401: {"model": Problem, "description": "a bearer token is required (CONDT_API_TOKEN)"}}


@router.post("", status_code=201, response_model=SweepCreated, dependencies=[TokenDep],
             responses=AUTH | {400: {"model": Problem, "description": "the body is not valid JSON"},
                               200: {"model": SweepEstimate, "description": "with dry_run: the "
                                     "estimate (runs, steps, wall time here); nothing is stored"}},
             summary="Submit a grid of variants x datasets x seeds (or, with dry_run, price it)")
def create_sweep(payload: SweepCreate, session: SessionDep, request: Request,
                 dry_run: Annotated[bool, Query(description="estimate only: runs, total steps and "
                                                "the wall time on this cluster")] = False):
    if dry_run:
        scheduler = request.app.state.scheduler
        cluster = (scheduler.status() or {}).get("ray") if scheduler is not None else None
        return JSONResponse(estimate_sweep(session, payload, cluster).model_dump(mode="json"))
    created = sweeps.submit_sweep(session, payload)
    request.app.state.status_cache.clear()  # after the commit: no poller caches the state before
    return created


@router.get("", response_model=list[SweepRow], summary="Every sweep, newest first, with run counts")
def list_sweeps(session: SessionDep) -> list[dict]:
    return sweeps.list_sweeps(session)


@router.get("/{sweep_id}", response_model=SweepDetail, responses=NOT_FOUND | status_feed.NOT_MODIFIED,
            summary="A sweep with each run's status, progress and latest metrics")
async def get_sweep(sweep_id: SweepId, request: Request) -> Response:
    """Rendered at most once per `CONDT_STATUS_CACHE_S` for all pollers, with an ETag (304 on
    If-None-Match) and gzip where accepted: `service.api.status_feed`."""
    return await status_feed.status_response(request, sweep_id, _render_sweep)


def _render_sweep(session, sweep_id: int) -> bytes:
    sweep = sweeps.get_sweep(session, sweep_id)
    if sweep is None:
        raise HTTPException(404, f"sweep {sweep_id} does not exist")
    return SweepDetail.model_validate(sweep).model_dump_json().encode()


@router.get("/{sweep_id}/search", response_model=SearchResults,
            responses={404: {"model": Problem, "description": "no such sweep, or it is not a search"}},
            summary="A search's configurations ranked by mean +- SE over seeds, and the best as a new sweep")
def search_results(sweep_id: SweepId, session: SessionDep,
                   seeds: Annotated[int, Query(ge=1, le=100, description="seeds of the `best` sweep")]
                   = search_runs.BEST_SEEDS) -> dict:
    body = search_runs.search_results(session, sweep_id, seeds)
    if body is None:
        if sweeps.get_sweep(session, sweep_id) is None:
            raise HTTPException(404, f"sweep {sweep_id} does not exist")
        raise HTTPException(404, f"sweep {sweep_id} is not a search (it has no 'search' block)")
    return body


@router.post("/{sweep_id}/cancel", response_model=SweepDetail, dependencies=[TokenDep],
             responses=NOT_FOUND | AUTH, summary="Cancel every queued or running run of the sweep")
def cancel_sweep(sweep_id: SweepId, session: SessionDep, request: Request) -> dict:
    cancelled = sweeps.cancel_sweep(session, sweep_id)
    request.app.state.status_cache.clear()  # after the commit: no poller caches the state before
    return cancelled
