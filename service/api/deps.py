"""What routes depend on: a database session per request, and the bearer token check."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service.auth import presented_token, token_matches
from service.core.config import get_settings

bearer = HTTPBearer(auto_error=False, description="required for mutating requests when the server "
                    "was started with CONDT_API_TOKEN")


async def get_session(request: Request) -> AsyncIterator[Session]:
    """A session per request, opened and closed on the event loop, never in a pool thread.

    Use it as `SessionDep` (scope "function"): the session closes, and gives its connection back,
    as soon as the route function returns, before the response is serialized. Holding it until
    the response is sent (scope "request") lets finished requests keep connections while the
    threads wait for one: under a few hundred concurrent requests that starves the pool."""
    session = request.app.state.db.sessions()
    try:
        yield session
    finally:
        session.close()


SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def require_token(request: Request,
                  _: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
    """With CONDT_API_TOKEN set, a mutating request must send `Authorization: Bearer <token>`
    (or carry the dashboard's cookie from /login, see `service.auth`)."""
    settings = get_settings()
    if not settings.api_token:
        return
    presented = presented_token(request)
    if presented is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            "this server requires a token for changes: send the header "
                            "'Authorization: Bearer <CONDT_API_TOKEN>'",
                            headers={"WWW-Authenticate": "Bearer"})
    if not token_matches(presented, settings):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


TokenDep = Depends(require_token)
