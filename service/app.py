"""The service's web app: the API routers, authentication and the scheduler.

`create_app()` reads the settings (`service.core.config`), opens the database, and on startup
starts the scheduler (a child process for `condt serve`, a thread in tests), which starts or
joins Ray; on shutdown it stops it. The dashboard's pages are mounted beside the API one floor
up, by `lab.app` (the dashboard reads through `service.sweeps` and `service.results`; the
service imports no dashboard code).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

import service
from service import auth, search
from service.api import status_feed
from service.api.cache import StatusCache
from service.api.main import api_router
from service.core.config import get_settings
from service.db import Database
from service.scheduler import Scheduler
from service.scheduler_process import SchedulerProcess
from service.sweeps import Conflict, NotFound

log = logging.getLogger("condt.service")


def create_app(*, scheduler: bool | None = None, scheduler_process: bool = False,
               on_fatal: Callable[[str], None] | None = None, log_level: str = "info") -> FastAPI:
    """With `scheduler_process` the scheduler runs in a child process (`condt serve`: the API
    stays responsive while Ray trains, see `service.scheduler_process`), else in a thread of
    this one (tests, embedding). `on_fatal(message)` is called when the scheduler cannot run at
    all, e.g. the embedded Ray did not start; `condt serve` then exits with the message."""
    settings = get_settings()
    db = Database(settings.resolved_database_url())
    run_scheduler = settings.scheduler if scheduler is None else scheduler

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not run_scheduler:
            app.state.scheduler = None
        elif scheduler_process:
            app.state.scheduler = SchedulerProcess(db, on_fatal, log_level)
        else:
            app.state.scheduler = Scheduler(db, settings, on_fatal=on_fatal)
        if app.state.scheduler is not None:
            app.state.scheduler.start()
        search.warm_up()  # Ray Tune's imports (seconds) before the first search is submitted
        try:
            yield
        finally:
            if app.state.scheduler is not None:
                app.state.scheduler.stop()
            db.dispose()

    app = FastAPI(title="ConDT Lab", version=service.__version__, lifespan=lifespan,
                  description="Sweeps of the Contrastive Decision Transformer variants on Ray, "
                              "tracked in MLflow, with the paper's tables reproduced.")
    app.state.db = db
    app.state.settings = settings
    app.state.scheduler = None
    app.state.status_cache = StatusCache(settings.status_cache_s)
    db.create_all()

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    app.middleware("http")(auth.protect_reads)
    status_feed.install(app)  # after (so in front of) protect_reads, which it applies itself
    app.include_router(auth.router)
    app.include_router(api_router)
    return app
