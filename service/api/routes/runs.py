"""/api/runs/{id}: one run's state, retry, metric histories, embedding export and files."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Request
from fastapi.responses import FileResponse

from service import results, sweeps
from service.api.deps import SessionDep, TokenDep
from service.api.schemas.common import Problem
from service.api.schemas.runs import MetricPoint, RunDetail

router = APIRouter(prefix="/runs", tags=["runs"])
RunId = Annotated[int, Path(ge=1, le=2**31 - 1, description="a run id")]
NOT_FOUND = {404: {"model": Problem, "description": "no such run (or file)"}}


@router.get("/{run_id}", response_model=RunDetail, responses=NOT_FOUND,
            summary="Status, progress, latest metrics, MLflow run id, error text and config")
def get_run(run_id: RunId, session: SessionDep) -> dict:
    run = sweeps.get_run(session, run_id)
    if run is None:
        raise HTTPException(404, f"run {run_id} does not exist")
    return run


@router.post("/{run_id}/retry", response_model=RunDetail, dependencies=[TokenDep],
             responses=NOT_FOUND | {409: {"model": Problem, "description": "not failed or cancelled"},
                                    401: {"model": Problem, "description": "token required"}},
             summary="Queue a failed or cancelled run again; it resumes from its checkpoint")
def retry_run(run_id: RunId, session: SessionDep, request: Request) -> dict:
    run = sweeps.retry_run(session, run_id)
    request.app.state.status_cache.clear()  # after the commit: no poller caches the state before
    return run


@router.get("/{run_id}/metrics", response_model=dict[str, list[MetricPoint]], responses=NOT_FOUND,
            summary="Every metric's history, from MLflow")
def run_metrics(run_id: RunId, session: SessionDep) -> dict:
    return results.run_metrics(session, run_id)


@router.get("/{run_id}/metrics/{name:path}", response_model=list[MetricPoint], responses=NOT_FOUND,
            summary="One metric's history, e.g. eval/return_mean or loss/dt")
def metric_history(run_id: RunId, name: str, session: SessionDep) -> list[dict]:
    return results.metric_history(session, run_id, name)


@router.get("/{run_id}/embeddings", response_model=dict[str, Any], responses=NOT_FOUND,
            summary="The run's embeddings.json (t-SNE of state-action latents, Fig. 4)")
def embeddings(run_id: RunId, session: SessionDep) -> dict:
    export = results.run_embedding_export(session, run_id)
    if export is None:
        raise HTTPException(404, f"run {run_id} has no embedding export (yet): it appears when the "
                            "run succeeds with eval.export_embeddings on")
    return export


@router.get("/{run_id}/files/{path:path}", response_class=FileResponse, responses=NOT_FOUND,
            summary="A file of the run's checkpoint directory (e.g. checkpoint.pt)")
def run_file(run_id: RunId, path: str, session: SessionDep) -> FileResponse:
    return FileResponse(sweeps.run_file(session, run_id, path))
