"""The service's state in a real PostgreSQL server: tables made safely by several processes at
once, and a sweep that runs on Ray to the end with its state there (the API's own tests run on
PostgreSQL too: tests/service/test_service_api.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from service_testing import TINY, lean, live_client, wait_for
from sqlalchemy import inspect, text

from service.db import Database

pytestmark = pytest.mark.slow(reason="starts a PostgreSQL server")
ROOT = Path(__file__).resolve().parents[2]


def test_create_all_is_safe_to_run_twice_and_from_several_processes_at_once(postgres_server):
    url = postgres_server("condt_create_all")
    code = f"from service.db import Database; db = Database({url!r}); db.create_all(); print(db.instance_id)"
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err[-800:] for _, err in outs]
    assert len({out.strip() for out, _ in outs}) == 1  # one instance id, made once
    db = Database(url)
    db.create_all()  # again, on tables that exist
    assert {"sweeps", "runs", "meta"} <= set(inspect(db.engine).get_table_names())
    db.dispose()


def test_a_sweep_runs_to_the_end_with_its_state_in_postgres(postgres_server, local_ray, stored_hopper):
    url = postgres_server("condt_runs")
    with live_client(url) as client:
        r = client.post("/api/sweeps", json={"variants": ["dt", "condt"], "datasets": ["hopper-medium"],
                                             "seeds": [0], "config": lean(TINY)})
        assert r.status_code == 201, r.text
        sweep_id = r.json()["id"]
        sweep = wait_for(lambda: (lambda s: s if s["status"] not in ("queued", "running") else None)(
            client.get(f"/api/sweeps/{sweep_id}").json()), 150, "the sweep to finish")
        assert sweep["status"] == "succeeded", [(x["status"], x["error"]) for x in sweep["runs"]]
        assert all(x["mlflow_run_id"] and x["step"] == x["total_steps"] for x in sweep["runs"])
        table = client.get(f"/api/results/gym?sweep_id={sweep_id}").json()
        assert {row["variant"] for row in table["rows"] if row["n"]} == {"dt", "condt"}
    db = Database(url)  # the state is in PostgreSQL itself
    with db.session() as s:
        assert s.execute(text("SELECT count(*) FROM runs WHERE status = 'succeeded'")).scalar() == 2
    db.dispose()
