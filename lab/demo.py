"""`condt demo` (what `make demo` runs): the service, and a small sweep of the five variants.

The server runs in the main thread (uvicorn handles Ctrl-C and shuts the scheduler and Ray down);
a helper thread waits for it, submits the sweep over HTTP like any client, prints the URLs and
reports progress until the sweep is done. Running the demo again reuses an unfinished or finished
demo sweep rather than starting another (after a crash, the scheduler resumes its runs).
The service is imported inside `run_demo` only, so the command line's help does not load it.
"""

from __future__ import annotations

import socket
import sys
import threading
import time
from argparse import Namespace
from pathlib import Path
from typing import Any

from condt.cli.http import ServiceError, request
from condt.config import VARIANTS

DEMO_NAME = "demo: the five variants on hopper-medium"
DATASET = "hopper-medium"
# the project's published reproductions (result bundles), imported by the demo
PUBLISHED = Path(__file__).resolve().parents[1] / "docs" / "reproduction"


def demo_config(steps: int) -> dict[str, Any]:
    """Small enough for the whole sweep in minutes on 2 cores, long enough to see learning."""
    return {
        "train": {"steps": steps, "pretrain_steps": max(steps // 3, 1), "warmup_steps": min(50, steps),
                  "log_every": 25, "checkpoint_every": 50},
        "eval": {"episodes": 5, "every": max(steps // 2, 1)},
        "model": {"embed_dim": 64, "n_layer": 2},
    }


def _wait_until_up(base: str, server, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.should_exit:
            return False
        try:
            request(base, "GET", "/api/health")
            return True
        except ServiceError:
            time.sleep(0.3)
    return False


def _find_demo_sweep(base: str, seeds: list[int]) -> dict[str, Any] | None:
    for sweep in request(base, "GET", "/api/sweeps"):
        if (sweep["name"] == DEMO_NAME and sweep["seeds"] == seeds and sweep["status"] in
                ("queued", "running", "succeeded")):
            return sweep
    return None


def _drive(base: str, server, steps: int, seeds: list[int], token: str | None) -> None:
    if not _wait_until_up(base, server):
        if not server.should_exit:  # else the main thread says why it stopped
            print("demo: the server did not come up; see the log above", file=sys.stderr)
        return
    sweep = _find_demo_sweep(base, seeds)
    if sweep is None:
        sweep = request(base, "POST", "/api/sweeps", {
            "name": DEMO_NAME, "variants": list(VARIANTS), "datasets": [DATASET], "seeds": seeds,
            "config": demo_config(steps)}, token)
        print(f"demo: submitted sweep {sweep['id']}: {len(sweep['runs'])} runs "
              f"({len(VARIANTS)} variants x {len(seeds)} seeds, {steps} steps each)")
    else:
        print(f"demo: continuing sweep {sweep['id']} from an earlier demo")
    print(f"\n  dashboard:  {base}\n  the sweep:  {base}/sweeps/{sweep['id']}\n"
          f"  Table 1:    {base}/results/gym\n  API docs:   {base}/docs\n\n"
          "demo: serving until Ctrl-C\n", flush=True)
    last = None
    while not server.should_exit:
        try:
            detail = request(base, "GET", f"/api/sweeps/{sweep['id']}")
        except ServiceError:
            time.sleep(2)
            continue
        counts = detail["counts"]
        line = (f"demo: sweep {detail['status']} {100 * detail['progress']:.0f}% - "
                + ", ".join(f"{n} {k}" for k, n in counts.items() if n))
        if line != last:
            print(line, flush=True)
            last = line
        if detail["status"] in ("succeeded", "failed", "cancelled"):
            _print_results(base, sweep["id"])
            return
        time.sleep(5)


def _print_results(base: str, sweep_id: int) -> None:
    table = request(base, "GET", f"/api/results/gym?sweep_id={sweep_id}")
    print(f"\ndemo: {table['title']} - {DATASET}, ours (generated data) vs the paper")
    for row in table["rows"]:
        if row["dataset"] != DATASET:
            continue
        ours = "-" if row["mean"] is None else f"{row['mean']:8.1f}"
        se = "" if row["se"] is None else f" +- {row['se']:.1f}"
        print(f"  {row['variant']:14s} ours {ours}{se:10s} (n={row['n']})   paper {row['paper_mean']}")
    print(f"\ndemo: done. The tables and figures: {base}/results/gym  (Ctrl-C to stop)", flush=True)


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        # as uvicorn binds: connections of a server stopped a moment ago (TIME_WAIT) do not
        # hold the port, a listening server does
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def run_demo(host: str = "127.0.0.1", port: int = 8000, steps: int = 300, seeds: int = 2) -> int:
    from lab.server import make_server
    from service.auth import exposure_problem
    from service.core.config import get_settings

    problem = exposure_problem(host, get_settings(), offer_insecure=False)
    if problem:
        print(f"demo: {problem}", file=sys.stderr)
        return 2
    if not _port_free(host, port):
        print(f"demo: port {port} on {host} is in use (is `condt serve` already running?); "
              f"stop it or pass --port", file=sys.stderr)
        return 2
    base = f"http://{host}:{port}"
    server, fatal = make_server(host, port, log_level="warning")
    driver = threading.Thread(target=_drive, args=(base, server, steps, list(range(seeds)),
                                                   get_settings().api_token), daemon=True)
    driver.start()
    server.run()
    if fatal:
        print(f"demo: stopped: {fatal[0]}", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args: Namespace) -> int:
    """The README's demo: a generated hopper dataset (if none is there), the service with the
    dashboard, and a small sweep of the five variants on it; serves until Ctrl-C."""
    from condt.data.registry import resolve

    if resolve(DATASET) is None:
        from condt.data.catalog import get_spec
        from condt.data.generators import generate
        from condt.data.generators.behaviour import has_policies

        if has_policies(get_spec(DATASET).env_name):
            # rollouts of the committed SAC medium policy: seconds, no learner
            print(f"demo: generating a small {DATASET} dataset (stored SAC behaviour policy) ...",
                  flush=True)
            generate(DATASET, transitions=args.transitions, seed=0)
        else:
            # a 300k-step ARS search (~40 s here) instead of the full budget (~100 s): a weaker
            # expert (return ~970 vs ~3300), which is plenty for a demo of the pipeline
            print(f"demo: generating a small {DATASET} dataset (ARS behaviour policy) ...",
                  flush=True)
            generate(DATASET, transitions=args.transitions, seed=0, ars_steps=300_000)
    from service.bundles.commands import import_published

    # the project's own reproductions: the dashboard opens on Table 1's published cells
    import_published(PUBLISHED, say=lambda line: print(f"demo: {line}", flush=True))
    return run_demo(host=args.host, port=args.port, steps=args.steps, seeds=args.seeds)
