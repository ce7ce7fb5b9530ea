"""How long `condt serve` takes to be usable on a fresh $CONDT_HOME: seconds from the process start
to `/api/health` answering, and to its scheduler reporting "running" (the embedded Ray up). Each
repetition starts a new service (`service_load.start_server`) and stops it. With `--source`, an
older source tree (e.g. `git worktree add /tmp/old <commit>`) is started in turn with this one,
alternating, so that both are measured in the same state of the machine; with `--python`, the
same tree run by another environment's interpreter (e.g. one installed without bytecode:
benchmarks/import_cost.py says how to make it).

    .venv/bin/python benchmarks/serve_start.py [--reps 3] [--source /tmp/old] [--python /tmp/raw/bin/python]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import cpu_header
from service_load import _get, start_server, stop_server


def start_once(source: Path | None, python: str | None = None,
               timeout_s: float = 300.0) -> tuple[float, float]:
    """(seconds to the API's first answer, seconds to the scheduler running)."""
    t0 = time.monotonic()
    proc, url = start_server(Path(tempfile.mkdtemp(prefix="serve-start-")), busy=True, source=source,
                             python=python)
    answered = time.monotonic() - t0
    try:
        while time.monotonic() - t0 < timeout_s:
            if _get(f"{url}/api/health")["scheduler"]["state"] == "running":
                return answered, time.monotonic() - t0
            time.sleep(0.1)
        raise SystemExit(f"the scheduler was not running after {timeout_s:.0f} s")
    finally:
        stop_server(proc)


def _spread(xs: list[float]) -> str:
    return f"{min(xs):.1f} / {statistics.median(xs):.1f} / {max(xs):.1f} s"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--source", type=Path, help="an older source tree, started in turn with this one")
    ap.add_argument("--python", help="another environment's python, starting this tree in turn")
    args = ap.parse_args(argv)
    print(cpu_header())
    trees: dict[str, tuple[Path | None, str | None]] = {"this tree": (None, None)}
    if args.source:
        trees[str(args.source)] = (args.source, None)
    if args.python:
        trees[f"this tree run by {args.python}"] = (None, args.python)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
    for _ in range(args.reps):
        for name, (source, python) in trees.items():
            times[name].append(start_once(source, python))
    for name, xs in times.items():
        api, sched = zip(*xs, strict=True)
        print(f"{name}: API answers {_spread(api)}, scheduler running {_spread(sched)} "
              f"(min / median / max of {args.reps})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
