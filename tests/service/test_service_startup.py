"""A controller whose embedded Ray cannot start says why and stops, in seconds.

Retrying is right for a remote cluster (it may come back); an embedded Ray that failed to start
fails the same way every time, so `condt serve` exits non-zero with the cause instead of serving a
dashboard where nothing ever runs. The Ray failure is real: RAY_TMPDIR names a path under a plain
file, so Ray cannot create its session directory.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time

import pytest


@pytest.fixture
def broken_ray_env(tmp_path):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a plain file where Ray's temp dir should go\n")
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "CONDT_API_TOKEN")}
    env.update(CONDT_HOME=str(tmp_path / "home"), RAY_TMPDIR=str(blocker / "ray"),
               CONDT_DATABASE_URL=f"sqlite:///{tmp_path / 'service.db'}")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow(reason="starts a condt serve controller process (its embedded Ray fails to start)")
def test_serve_exits_non_zero_within_30_s_naming_the_cause_when_the_embedded_ray_cannot_start(
        broken_ray_env, tmp_path):
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "lab", "serve", "--port", str(_free_port())],
                          env=broken_ray_env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert elapsed < 30, f"took {elapsed:.1f} s"
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("condt serve: stopped: the embedded Ray did not start"), proc.stderr[-3000:]
    assert "RAY_TMPDIR" in last and "not-a-directory" in last and "RAY_ADDRESS" in last


HEALTH_AND_PAGE = textwrap.dedent("""
    import json, time
    from fastapi.testclient import TestClient
    from lab.app import create_app

    told = []
    with TestClient(create_app(scheduler_process=True, on_fatal=told.append)) as client:
        deadline = time.monotonic() + 30
        while not told and time.monotonic() < deadline:
            time.sleep(0.1)
        health = client.get("/api/health").json()
        page = client.get("/results/gym").text
    print(json.dumps({"told": told, "health": health, "banner": "Runs cannot start" in page,
                      "cause_on_page": "embedded Ray did not start" in page}))
""")


@pytest.mark.slow(reason="starts an app with a scheduler process in a subprocess (its Ray fails to start)")
def test_health_and_every_page_report_a_scheduler_process_that_cannot_start_ray(broken_ray_env, tmp_path):
    proc = subprocess.run([sys.executable, "-c", HEALTH_AND_PAGE], env=broken_ray_env,
                          capture_output=True, text=True, timeout=90, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out["told"]) == 1 and "embedded Ray did not start" in out["told"][0]
    assert out["health"]["status"] == "degraded" and out["health"]["database"] == "ok"
    assert out["health"]["scheduler"]["state"] == "failed"
    assert out["health"]["scheduler"]["last_error"] == out["told"][0]
    assert out["banner"] and out["cause_on_page"]


def test_a_cluster_that_does_not_answer_is_reported_while_the_scheduler_still_waits(tmp_path, monkeypatch):
    """ray.init to an unreachable RAY_ADDRESS can hang for minutes before it raises: after
    SLOW_CONNECT_S the status already says so (and the banner shows it). The backend here stands
    in for the network: its connect blocks until released, as Ray's does."""
    import threading

    from service import scheduler as scheduler_module
    from service.core.config import Settings
    from service.db import Database
    from service.scheduler import connection

    class Unanswered:
        address = "10.255.255.1:6379"  # never contacted: connect() below only waits
        released = threading.Event()

        def connect(self):
            self.released.wait(30)
            raise ConnectionError("no answer")

        def shutdown(self):
            pass

    monkeypatch.setattr(connection, "SLOW_CONNECT_S", 0.3)
    db = Database(f"sqlite:///{tmp_path / 'service.db'}")
    db.create_all()
    backend = Unanswered()
    sched = scheduler_module.Scheduler(db, Settings(), backend=backend)
    sched.start()
    try:
        assert sched.problem() is None  # connecting, not yet slow
        time.sleep(0.6)
        problem = sched.problem()
        assert sched.status()["state"] == "connecting"
        assert problem and "still connecting to the Ray cluster at 10.255.255.1:6379" in problem
    finally:
        backend.released.set()
        sched.stop(10)
        db.dispose()


def test_create_all_adds_this_versions_columns_to_a_database_an_older_version_made(tmp_path):
    """A database the previous version made (its hand-written migrations, no alembic_version)
    is stamped at the revision its columns say and upgraded: the search and resources columns
    are added to its tables (every landed schema: tests/service/test_migrations.py)."""
    from sqlalchemy import inspect, text

    from service.db import Database, head_revision
    from service.sweeps import list_sweeps

    url = f"sqlite:///{tmp_path / 'older.db'}"
    old = Database(url)
    old.create_all()
    added = {"runs": ["config_index", "params", "stop_reason", "stop_step", "origin"],
             "sweeps": ["search", "searcher_state", "stopper_state", "resources"]}
    with old.engine.begin() as conn:  # the tables as the previous version made them
        conn.execute(text("DROP TABLE alembic_version"))
        conn.execute(text("DROP INDEX ix_runs_config_index"))
        for table in ("bundle_metrics", "bundle_sweeps", "bundles"):  # results bundles came later
            conn.execute(text(f"DROP TABLE {table}"))
        for table, columns in added.items():
            for column in columns:
                conn.execute(text(f'ALTER TABLE {table} DROP COLUMN "{column}"'))
    old.dispose()

    db = Database(url)
    assert db.create_all() == ("0002", head_revision())
    assert db.create_all() == (head_revision(),) * 2  # and again: nothing left to add
    for table, columns in added.items():
        assert set(columns) <= {c["name"] for c in inspect(db.engine).get_columns(table)}
    assert "ix_runs_config_index" in {i["name"] for i in inspect(db.engine).get_indexes("runs")}
    with db.session() as s:
        assert list_sweeps(s) == []


@pytest.mark.skipif(not os.path.exists("/proc/self/autogroup"), reason="this kernel has no autogroups")
def test_the_scheduler_process_lowers_its_sessions_autogroup_and_a_session_started_from_it_shares_it():
    # in a session of its own, as `condt serve` starts the scheduler: writing /proc/self/autogroup
    # here would lower the test runner's own session
    code = textwrap.dedent("""
        import subprocess, sys
        from service.scheduler_process import lower_autogroup
        print(lower_autogroup(None))
        print(lower_autogroup(17))
        # a child forked as Ray forks its services and workers (no setsid) is in the same group
        print(subprocess.run(["cat", "/proc/self/autogroup"], capture_output=True, text=True).stdout.strip())
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         start_new_session=True, check=True).stdout.split("\n")
    assert out[0] == "None"  # unset: left alone
    assert out[1].endswith("nice 17"), out
    assert out[2] == out[1]
    # the test runner's own group is untouched (it reads empty where it is the kernel's default
    # group: a runner never started with setsid, e.g. in a container)
    with open("/proc/self/autogroup") as f:
        assert f.read().split()[:1] != out[1].split()[:1]


def test_the_api_starts_without_torch_or_scipy_stats():
    # `condt serve`'s API and its scheduler process: torch (1.4 s to import here) is for the
    # trials, and scipy.stats (1.6 s) for a table's p-values, imported where they are computed
    code = ("import sys, lab.app, service.scheduler_process, worker.ray_backend, worker.trial; "
            "heavy = [m for m in ('torch', 'scipy.stats', 'mlflow') if m in sys.modules]; "
            "assert not heavy, heavy")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
