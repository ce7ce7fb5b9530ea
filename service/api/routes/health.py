"""/api/health: is the controller up, can it reach its database, and how is the scheduler."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from sqlalchemy import text

import service
from condt.paths import condt_home
from condt.tracking import tracking_uri
from service import mlflow_reader
from service.scheduler import problem_of

router = APIRouter(tags=["health"])


@router.get("/health", summary="Liveness, database, scheduler and Ray status")
def health(request: Request) -> dict[str, Any]:
    db = request.app.state.db
    try:
        with db.session() as s:
            s.execute(text("SELECT 1"))
        database = "ok"
    except Exception as exc:
        database = f"error: {type(exc).__name__}: {exc}"
    scheduler = request.app.state.scheduler
    status = scheduler.status() if scheduler is not None else {"state": "disabled"}  # one read
    mlflow = mlflow_reader.probe()
    ok = database == "ok" and problem_of(status) is None and mlflow is None
    return {"status": "ok" if ok else "degraded", "version": service.__version__,
            "database": database, "condt_home": str(condt_home()), "mlflow_tracking_uri": tracking_uri(),
            "mlflow": "ok" if mlflow is None else mlflow, "scheduler": status}
