"""The web app as `condt serve` serves it: the service's API (`service.app`) with the dashboard's
pages (`dashboard.routes`) mounted beside it."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI

from service.app import create_app as create_api


def create_app(**options: Any) -> FastAPI:
    """`service.app.create_app(**options)` with the dashboard's router included."""
    from dashboard.routes import router

    app = create_api(**options)
    app.include_router(router)
    return app
