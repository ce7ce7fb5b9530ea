"""A real `condt serve` (API + dashboard + scheduler + embedded Ray + MLflow SQLite) on 127.0.0.1,
a tiny real dataset, and headless Debian chromium driven by Playwright.

The service runs in its own process with its own ``$CONDT_HOME``; every fixture stops what it
started. Screenshots go to ``$CONDT_SCREENSHOT_DIR`` or a pytest temporary folder (printed).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _prepare_home(home: Path) -> str:
    """Real Hopper-v5 rollouts of noisy linear policies (seconds), imported as hopper-medium, and
    the MLflow store created once: two trials that both find no store race to migrate it
    (sqlite "duplicate column name: step"), so the first sweep's runs must not be the ones to."""
    tests = str(Path(__file__).resolve().parents[1])  # where small_datasets.py lives
    code = ("from condt.data import store; from condt import tracking; "
            f"import sys; sys.path.append({tests!r}); from small_datasets import rollout_dataset; "
            "tracking.experiment_id(tracking.client()); "
            "print(store.save_dataset(rollout_dataset(episodes=40), "
            "store.dataset_id_for('hopper-medium', 'imported')))")
    out = subprocess.run([sys.executable, "-c", code], env=_env(home), capture_output=True, text=True,
                         timeout=120, check=True)
    return out.stdout.strip()


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("CONDT_", "MLFLOW_TRACKING", "RAY_ADDRESS"))}
    env.update(CONDT_HOME=str(home), MINARI_DATASETS_PATH=str(home / "datasets"), HF_HUB_OFFLINE="1",
               MLFLOW_DISABLE_TELEMETRY="true", RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1")
    return env


@pytest.fixture(scope="package")
def live_service(tmp_path_factory):
    """Base URL of a running `condt serve --port P` (127.0.0.1 only), one for the browser tests
    and the sweep client's (a start costs a dataset, Ray and the app: tens of seconds), stopped
    when they have run (its embedded Ray must not outlive them: the package scope needs this
    folder's `__init__.py`)."""
    home = tmp_path_factory.mktemp("e2e_home")
    _prepare_home(home)
    port = _free_port()
    log = open(home / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "lab", "serve", "--host", "127.0.0.1",
                             "--port", str(port)], env=_env(home), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=Path(__file__).resolve().parents[2])
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"condt serve exited ({proc.returncode}):\n"
                                   f"{(home / 'serve.log').read_text()[-3000:]}")
            try:  # its scheduler running, the embedded Ray up: the scheduler runs at nice 19, so
                # a Ray start that the first tests' browser and rate measurement share the cores
                # with took 30 s and more, and the first sweep waited for it
                health = httpx.get(f"{base}/api/health", timeout=2)
                if health.status_code == 200 and health.json()["scheduler"]["state"] == "running":
                    break
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("condt serve's scheduler was not running in 90 s:\n"
                                   f"{(home / 'serve.log').read_text()[-3000:]}")
            time.sleep(0.3)
        yield base
    finally:
        proc.send_signal(signal.SIGINT)  # uvicorn's graceful stop: the scheduler stops Ray
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the group this fixture started, nothing else
            proc.wait(timeout=10)
        log.close()


@pytest.fixture(scope="session")
def screenshot_dir(tmp_path_factory) -> Path:
    folder = os.environ.get("CONDT_SCREENSHOT_DIR")
    path = Path(folder) if folder else tmp_path_factory.mktemp("dashboard-screenshots")
    path.mkdir(parents=True, exist_ok=True)
    print(f"\nscreenshots: {path}")
    return path


@pytest.fixture(scope="session")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, live_service):
    """A fresh page at 1280x800 that records console errors and any request off this machine."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.errors = []
    # chromium logs every non-2xx fetch as a console error; a 422 is the API answering a bad form
    pg.on("console", lambda m: pg.errors.append(m.text)
          if m.type == "error" and "status of 422" not in m.text else None)
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    pg.on("request", lambda r: pg.errors.append(f"off-machine request {r.url}")
          if not r.url.startswith(("http://127.0.0.1", "data:", "blob:", "about:")) else None)
    yield pg
    context.close()
