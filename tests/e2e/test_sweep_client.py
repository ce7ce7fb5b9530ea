"""`condt sweep submit FILE --wait` and `condt sweep status ID` against a real `condt serve`, and the
dry run's estimate against the wall time the same sweep then takes."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.slow(reason="starts a condt serve controller process and trains sweeps on it")
ROOT = Path(__file__).resolve().parents[2]
# the paper's model at a quarter of its width and depth, a few hundred steps: long enough that
# training and evaluation, not the per-run start, are most of the wall time
SWEEP = {"name": "client test", "variants": ["dt", "condt"], "datasets": ["hopper-medium"],
         "seeds": [0, 1],
         "config": {"model": {"embed_dim": 64, "n_layer": 1},
                    "train": {"steps": 200, "pretrain_steps": 100, "warmup_steps": 20, "log_every": 50},
                    "eval": {"episodes": 3, "every": 100, "max_steps": 200}}}


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lab", "sweep", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_submit_waits_to_the_end_and_the_estimate_is_within_2x_of_the_wall_time(live_service, tmp_path):
    file = tmp_path / "sweep.json"
    file.write_text(json.dumps(SWEEP))
    stored = httpx.get(f"{live_service}/api/sweeps", timeout=10).json()  # the browser tests' sweeps
    deadline = time.monotonic() + 300
    while True:  # the first dry run starts measuring this machine's rates
        dry = _cli("submit", str(file), "--url", live_service, "--dry-run")
        assert dry.returncode == 0, dry.stderr
        assert "measuring" in dry.stdout or "estimated wall time" in dry.stdout, dry.stdout
        if "estimated wall time: " in dry.stdout:  # its own kinds measured, not "(provisional)"
            break
        assert time.monotonic() < deadline, f"the rates were not measured in 300 s:\n{dry.stdout}"
        time.sleep(2)
    assert "4 runs (4 can start), 1,000 gradient steps" in dry.stdout
    # timed on a quiet service: the browser tests' last sweep cancelled and its trials gone, and no
    # other kind's measurement still running beside the trials (it would share their cores)
    while True:
        estimate = httpx.post(f"{live_service}/api/sweeps?dry_run=true", json=SWEEP, timeout=30).json()
        if estimate["queued_ahead"] == 0 and not estimate["measuring_any"]:
            break
        assert time.monotonic() < deadline, f"the service did not go quiet in 300 s: {estimate}"
        time.sleep(2)
    assert not estimate["provisional"] and estimate["kinds_measured"] == 2, estimate
    assert httpx.get(f"{live_service}/api/sweeps", timeout=10).json() == stored  # dry runs store nothing

    t0 = time.monotonic()
    done = _cli("submit", str(file), "--url", live_service, "--yes", "--wait", "--quiet", timeout=600)
    wall = time.monotonic() - t0
    assert done.returncode == 0, done.stdout + done.stderr
    sweep_id = int(re.search(r"submitted sweep (\d+)", done.stdout).group(1))
    assert f"sweep {sweep_id} succeeded 100% (4 succeeded)" in done.stdout
    ratio = estimate["wall_seconds"] / wall
    print(f"\nestimate {estimate['wall_seconds']:.0f} s, measured {wall:.0f} s, ratio {ratio:.2f}")
    runs = httpx.get(f"{live_service}/api/sweeps/{sweep_id}", timeout=10).json()["runs"]
    took = [(r["variant"], r["seed"], r.get("started_at"), r.get("finished_at")) for r in runs]
    assert 0.5 <= ratio <= 2.0, (wall, took, estimate)

    status = _cli("status", str(sweep_id), "--url", live_service)
    assert status.returncode == 0 and status.stdout.count("succeeded") >= 4, status.stdout
    missing = _cli("status", "999", "--url", live_service)
    assert missing.returncode == 2 and "404" in missing.stderr and "does not exist" in missing.stderr


def test_bad_sweep_files_and_payloads_are_errors_that_say_why(live_service, tmp_path):
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    out = _cli("submit", str(bad_json), "--url", live_service)
    assert out.returncode == 2 and "not valid JSON" in out.stderr
    bad_variant = tmp_path / "variant.json"
    bad_variant.write_text(json.dumps({**SWEEP, "variants": ["dt", "nope"]}))
    out = _cli("submit", str(bad_variant), "--url", live_service, "--yes")
    assert out.returncode == 2 and "422" in out.stderr and "variants" in out.stderr
    out = _cli("submit", str(ROOT / "sweeps" / "hopper-smoke.json"), "--url", "http://127.0.0.1:9")
    assert out.returncode == 2 and "no ConDT Lab service" in out.stderr


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="this kernel has no autogroups")
def test_condt_serves_scheduler_process_runs_in_an_autogroup_of_nice_19_apart_from_the_api(live_service):
    deadline = time.monotonic() + 120
    while (scheduler := httpx.get(f"{live_service}/api/health", timeout=10).json()["scheduler"])[
            "state"] == "starting":  # published by the parent, with the parent's pid
        assert time.monotonic() < deadline, scheduler
        time.sleep(0.5)
    group = Path(f"/proc/{scheduler['process']['pid']}/autogroup").read_text().split()
    assert group[1:] == ["nice", "19"], group
    # the runner's group: empty where it is the kernel's default one (a runner never started with
    # setsid, e.g. a container's), which is apart from the scheduler's in any case
    assert Path("/proc/self/autogroup").read_text().split()[:1] != group[:1]
