"""Who may use the service: the bearer token, exposed addresses, and read protection.

* `CONDT_API_TOKEN` set: every change (submit, cancel, retry, a dry run) needs
  ``Authorization: Bearer <token>`` or the dashboard's session cookie.
* `condt serve` on an address other than loopback without a token refuses to start
  (`exposure_problem`), unless `--insecure` says the open API is meant.
* `CONDT_PROTECT_READS=1` (needs the token): every route and page needs it too, `/api/health`
  alone excepted (load balancers probe it; it says only whether the service is up). A browser
  gives it once on `/login`, which sets an HttpOnly, SameSite=Strict cookie; API clients send the
  bearer header as for changes.
"""

from __future__ import annotations

import html
import ipaddress
import secrets
from urllib.parse import parse_qs, quote, urlsplit

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from service.core.config import Settings, get_settings

COOKIE = "condt_token"
OPEN_PATHS = ("/api/health", "/login", "/logout", "/static/")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


MAKE_TOKEN = "export CONDT_API_TOKEN=$(python -c 'import secrets; print(secrets.token_urlsafe())')"


def exposure_problem(host: str, settings: Settings, insecure: bool = False,
                     offer_insecure: bool = True) -> str | None:
    """Why the service must not start on `host` with these settings, if it must not."""
    if settings.protect_reads and not settings.api_token:
        return f"CONDT_PROTECT_READS=1 needs a token to check: set CONDT_API_TOKEN (e.g. `{MAKE_TOKEN}`)"
    if is_loopback(host) or settings.api_token or insecure:
        return None
    return (f"refusing to serve on {host} without a token: anyone who can reach it could submit and "
            "cancel work on the cluster. Set CONDT_API_TOKEN (and CONDT_PROTECT_READS=1 to guard "
            "the results too)" + (", or pass --insecure if an open API on this network is what you "
                                  "want" if offer_insecure else ""))


def token_matches(presented: str | None, settings: Settings | None = None) -> bool:
    token = (settings or get_settings()).api_token
    return bool(token) and presented is not None and secrets.compare_digest(
        presented.encode(), token.encode())


def presented_token(request: Request) -> str | None:
    """The bearer token of the request, else the dashboard's cookie."""
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() == "bearer" and value:
        return value.strip()
    return request.cookies.get(COOKIE)


async def protect_reads(request: Request, call_next) -> Response:
    """The middleware of `CONDT_PROTECT_READS=1`: no valid token, no answer (API: 401 JSON;
    pages: the login page, which brings the browser back)."""
    settings = get_settings()
    path = request.url.path
    if not settings.protect_reads or path.startswith(OPEN_PATHS) or token_matches(
            presented_token(request), settings):
        return await call_next(request)
    if path.startswith("/api/") or path in ("/docs", "/openapi.json", "/redoc"):
        return JSONResponse({"detail": "this server protects reads too: send 'Authorization: Bearer "
                             "<CONDT_API_TOKEN>'"}, status_code=401,
                            headers={"WWW-Authenticate": "Bearer"})
    target = path + (f"?{request.url.query}" if request.url.query else "")
    return RedirectResponse(f"/login?next={quote(target, safe='')}", status_code=303)


router = APIRouter(include_in_schema=False)


def _safe_next(target: str | None) -> str:
    """Only a path on this server (no scheme, no host): never a redirect elsewhere."""
    if not target:
        return "/"
    parts = urlsplit(target)
    if parts.scheme or parts.netloc or not target.startswith("/") or target.startswith("//"):
        return "/"
    return target


def _login_page(next_path: str, error: str | None = None) -> HTMLResponse:
    problem = f'<p role="alert" class="error">{html.escape(error)}</p>' if error else ""
    body = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1"><title>ConDT Lab: token</title>
<link rel="stylesheet" href="/static/dashboard.css"></head><body><main class="narrow">
<h1>ConDT Lab</h1><p>This server asks for its API token (<code>CONDT_API_TOKEN</code>) once; this
browser then keeps it in a cookie for the session.</p>{problem}
<form method="post" action="/login">
<input type="hidden" name="next" value="{html.escape(next_path)}">
<label for="token">Token</label>
<input type="password" id="token" name="token" autocomplete="current-password" required autofocus>
<button class="button primary" type="submit">Continue</button></form></main></body></html>"""
    return HTMLResponse(body, status_code=401 if error else 200)


@router.get("/login", response_class=HTMLResponse)
def login_page(next: str | None = None) -> HTMLResponse:
    return _login_page(_safe_next(next))


@router.post("/login")
async def login(request: Request) -> Response:
    form = parse_qs((await request.body()).decode(errors="replace"))
    token = (form.get("token") or [""])[0].strip()
    target = _safe_next((form.get("next") or ["/"])[0])
    settings = get_settings()
    if not token_matches(token, settings):
        return _login_page(target, "That is not this server's token." if settings.api_token
                           else "This server has no token to check (CONDT_API_TOKEN is not set).")
    response = RedirectResponse(target, status_code=303)
    response.set_cookie(COOKIE, token, httponly=True, samesite="strict",
                        secure=request.url.scheme == "https")
    return response


@router.post("/logout")
def logout() -> Response:
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(COOKIE)
    return response
