"""`condt serve`: the API, the dashboard and the scheduler in one uvicorn process (`lab.app`).

When the scheduler cannot run at all (the embedded Ray did not start), the server stops at once
and `serve` returns 1 with the cause on stderr, rather than serving a dashboard where nothing can
ever happen. A remote cluster that cannot be reached is different: it may come back, so the
scheduler retries and every page says what is wrong meanwhile.
"""

from __future__ import annotations

import logging
import sys

import uvicorn

from lab.app import create_app


def make_server(host: str, port: int, log_level: str = "info") -> tuple[uvicorn.Server, list[str]]:
    """The uvicorn server over a new app, and the list that receives the scheduler's fatal
    error (if any) once `server.run()` has returned because of it."""
    fatal: list[str] = []
    server: uvicorn.Server | None = None

    def on_fatal(message: str) -> None:
        fatal.append(message)
        if server is not None:  # the scheduler starts inside server.run(), so it always is
            server.should_exit = True

    from service.core.config import get_settings

    app = create_app(scheduler_process=get_settings().scheduler_process, on_fatal=on_fatal,
                     log_level=log_level)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level,
                                           access_log=False))
    return server, fatal


def serve(host: str = "127.0.0.1", port: int = 8000, log_level: str = "info",
          insecure: bool = False) -> int:
    """Serve until stopped: 0; the scheduler could not run: 1; refused to start (an exposed
    address without a token, see `service.auth.exposure_problem`): 2."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from service.auth import exposure_problem, is_loopback
    from service.core.config import get_settings

    settings = get_settings()
    problem = exposure_problem(host, settings, insecure)
    if problem:
        print(f"condt serve: {problem}", file=sys.stderr)
        return 2
    if insecure and not is_loopback(host) and not settings.api_token:
        logging.getLogger("condt.service").warning(
            "serving %s with --insecure and no CONDT_API_TOKEN: anyone who can reach this port "
            "can submit and cancel sweeps", host)
    server, fatal = make_server(host, port, log_level)
    server.run()
    if fatal:
        print(f"condt serve: stopped: {fatal[0]}", file=sys.stderr)
        return 1
    return 0
