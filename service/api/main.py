"""The API router: every resource under /api."""

from fastapi import APIRouter

from service.api.routes import bundles, health, results, runs, sweeps

api_router = APIRouter(prefix="/api")
for module in (sweeps, runs, results, bundles, health):
    api_router.include_router(module.router)
