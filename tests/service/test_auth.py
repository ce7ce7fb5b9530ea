"""Exposed deployments are closed by default: `condt serve` on a non-loopback address needs a
token (or --insecure), and CONDT_PROTECT_READS=1 puts every route and page behind it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from service_testing import live_client

from service.auth import exposure_problem, is_loopback
from service.core.config import Settings

ROOT = Path(__file__).resolve().parents[2]


def _serve(*args: str, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("CONDT_API_TOKEN")}
    return subprocess.run([sys.executable, "-m", "lab", "serve", *args], capture_output=True,
                          text=True, timeout=60, cwd=ROOT, env={**clean, **env})


@pytest.mark.slow(reason="runs condt serve in two subprocesses (it refuses to start)")
def test_serving_every_interface_without_a_token_exits_naming_the_token_and_the_flag():
    out = _serve("--host", "0.0.0.0", "--port", "1")
    assert out.returncode == 2
    assert "CONDT_API_TOKEN" in out.stderr and "--insecure" in out.stderr
    reads = _serve("--host", "127.0.0.1", "--port", "1", CONDT_PROTECT_READS="1")
    assert reads.returncode == 2 and "CONDT_PROTECT_READS=1 needs a token" in reads.stderr


@pytest.mark.parametrize("host,loopback", [("127.0.0.1", True), ("::1", True), ("localhost", True),
                                           ("127.0.0.2", True), ("0.0.0.0", False), ("::", False),
                                           ("10.0.0.5", False), ("example.org", False)])
def test_only_loopback_addresses_serve_without_a_token(host, loopback):
    assert is_loopback(host) is loopback
    assert (exposure_problem(host, Settings()) is None) is loopback
    assert exposure_problem(host, Settings(api_token="t")) is None
    assert exposure_problem(host, Settings(), insecure=True) is None


@pytest.fixture(scope="module")
def guarded(tmp_path_factory, stored_hopper):
    with live_client(tmp_path_factory.mktemp("auth") / "service.db", scheduler=False,
                     CONDT_API_TOKEN="sesame", CONDT_PROTECT_READS="1") as client:
        yield client


def test_protected_reads_need_the_token_on_every_route_but_health(guarded):
    guarded.cookies.clear()
    for path in ("/api/sweeps", "/api/results/gym", "/api/datasets", "/openapi.json", "/docs"):
        r = guarded.get(path)
        assert r.status_code == 401 and "Bearer" in r.json()["detail"], path
    assert guarded.get("/api/sweeps", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert guarded.get("/api/sweeps", headers={"Authorization": "Bearer sesame"}).status_code == 200
    assert guarded.get("/api/health").status_code == 200
    page = guarded.get("/results/gym?view=best", follow_redirects=False)
    assert page.status_code == 303
    assert page.headers["location"] == "/login?next=%2Fresults%2Fgym%3Fview%3Dbest"


def test_the_dashboard_asks_once_and_keeps_the_token_in_a_strict_cookie(guarded):
    guarded.cookies.clear()
    assert 'name="token"' in guarded.get("/login?next=/results/gym").text
    wrong = guarded.post("/login", content="token=nope&next=%2Fresults%2Fgym",
                         headers={"Content-Type": "application/x-www-form-urlencoded"},
                         follow_redirects=False)
    assert wrong.status_code == 401 and "That is not this server" in wrong.text
    right = guarded.post("/login", content="token=sesame&next=%2Fresults%2Fgym",
                         headers={"Content-Type": "application/x-www-form-urlencoded"},
                         follow_redirects=False)
    assert right.status_code == 303 and right.headers["location"] == "/results/gym"
    cookie = right.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    assert guarded.get("/results/gym").status_code == 200  # the cookie now travels
    assert guarded.get("/api/sweeps").status_code == 200
    # the cookie also allows the dashboard's own changes
    body = {"variants": ["dt"], "datasets": ["hopper-medium"], "seeds": [0]}
    assert guarded.post("/api/sweeps", json=body).status_code == 201
    guarded.post("/logout")
    guarded.cookies.clear()
    assert guarded.get("/api/sweeps").status_code == 401


@pytest.mark.parametrize("target", ["//evil.example/x", "https://evil.example/", "javascript:alert(1)"])
def test_login_never_redirects_off_this_server(guarded, target):
    r = guarded.post("/login", data={"token": "sesame", "next": target}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/"
