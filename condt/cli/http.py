"""The command line's HTTP client of the service (`condt demo`, `condt sweep`): JSON in and out,
standard library only, and errors that say what went wrong in the service's own words."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any


class ServiceError(RuntimeError):
    """The service answered with an error, or could not be reached; `str()` says which and why."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


def _detail(body: bytes) -> str:
    """FastAPI's `detail`: a string, or pydantic's list of {loc, msg} (one line per problem)."""
    try:
        detail = json.loads(body).get("detail", body.decode(errors="replace"))
    except (ValueError, AttributeError):
        return body.decode(errors="replace")[:500]
    if isinstance(detail, list):
        lines = []
        for e in detail:
            loc = ".".join(str(p) for p in e.get("loc", []) if p != "body")
            lines.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return "\n".join(lines)
    return str(detail)


def request(base: str, method: str, path: str, body: dict[str, Any] | None = None,
            token: str | None = None, timeout: float = 30.0) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base.rstrip("/") + path, data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        detail = _detail(exc.read())
        if exc.code == 401:
            detail += "\n(pass --token or set CONDT_API_TOKEN to the service's token)"
        raise ServiceError(f"{method} {path}: {exc.code} {exc.reason}\n{detail}", exc.code) from None
    except (urllib.error.URLError, ConnectionError, TimeoutError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise ServiceError(f"no ConDT Lab service at {base} ({reason}); start one with `make demo` "
                           "or `condt serve`, or pass --url") from None
