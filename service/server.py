"""`condt serve`: the API, the dashboard and the scheduler in one uvicorn process."""

from __future__ import annotations

import logging

import uvicorn

from service.app import create_app


def serve(host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from service.core.config import get_settings

    if host not in ("127.0.0.1", "localhost", "::1") and not get_settings().api_token:
        logging.getLogger("condt.service").warning(
            "binding %s without CONDT_API_TOKEN: anyone who can reach this port can submit and "
            "cancel sweeps. Set CONDT_API_TOKEN first.", host)
    uvicorn.run(create_app(), host=host, port=port, log_level=log_level, access_log=False)
