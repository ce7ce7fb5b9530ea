"""What a new Python process pays before it does any work: seconds to import what a trial, the
controller and Ray's own processes import, for this interpreter's environment against another
one (`--against`, e.g. a venv installed without bytecode), alternating, in fresh processes.

Every trial is a new Ray actor process, and every `ray.init` starts seven Python processes of
Ray's own; where PYTHONDONTWRITEBYTECODE is set, a package installed without its bytecode is
compiled from source by each of them, every time. `make setup` compiles the venv's packages
after every install; the share of compiled modules is printed for each environment.

    .venv/bin/python benchmarks/import_cost.py [--reps 5] [--against /path/to/other/bin/python]

An environment as `make setup` made it before it compiled bytecode, to compare against:

    python3 -m venv /tmp/raw && /tmp/raw/bin/pip install -q uv==0.13.15
    /tmp/raw/bin/uv pip install -q --python /tmp/raw/bin/python --no-deps -r requirements.lock
    /tmp/raw/bin/pip install -q torch==2.13.0   # its dependencies are in the lock: torch alone
    /tmp/raw/bin/uv pip install -q --python /tmp/raw/bin/python --no-deps -e .
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

from common import cpu_header

# what a trial imports before its first step (torch._dynamo: torch's optimizers import it when
# the first one is made), what the controller imports, and Ray's own processes
MODULES = ["mlflow", "torch._dynamo", "ray", "lab.app"]
REPO = Path(__file__).resolve().parents[1]

_TIME_ONE = ("import importlib, sys, time; t = time.perf_counter(); importlib.import_module(sys.argv[1]); "
             "print(time.perf_counter() - t)")
_COMPILED = """
import importlib.util, pathlib, sys
root = pathlib.Path(sys.argv[1])
pkgs = ("mlflow", "sympy", "pandas", "ray", "aiohttp", "grpc")
src = [p for pkg in pkgs for p in (root / pkg).rglob("*.py")]
have = sum(pathlib.Path(importlib.util.cache_from_source(str(p))).exists() for p in src)
print(f"{have}/{len(src)}")
"""


def _site_packages(python: str) -> str:
    return subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()


def compiled_share(python: str) -> str:
    """'have/all' source files of the big packages that have their bytecode beside them."""
    return subprocess.run([python, "-c", _COMPILED, _site_packages(python)], capture_output=True,
                          text=True, check=True).stdout.strip()


def import_seconds(python: str, module: str) -> float:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "MLFLOW_DISABLE_TELEMETRY": "true",
           "RAY_USAGE_STATS_ENABLED": "0"}
    out = subprocess.run([python, "-c", _TIME_ONE, module], capture_output=True, text=True, env=env,
                         cwd=REPO, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _spread(xs: list[float]) -> str:
    return f"{min(xs):.2f} / {statistics.median(xs):.2f} / {max(xs):.2f} s"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--against", help="another environment's python, timed in turn with this one")
    args = ap.parse_args(argv)
    print(cpu_header())
    pythons = [sys.executable] + ([args.against] if args.against else [])
    for py in pythons:
        print(f"{py}: bytecode beside {compiled_share(py)} source files of mlflow, sympy, pandas, ray, "
              "aiohttp, grpc")
    times = {(py, m): [] for py in pythons for m in MODULES}
    for _ in range(args.reps):  # alternating: a slow spell of the machine hits both
        for m in MODULES:
            for py in pythons:
                times[py, m].append(import_seconds(py, m))
    print(f"seconds to import, in a new process (min / median / max of {args.reps}; "
          "PYTHONDONTWRITEBYTECODE=1):")
    for m in MODULES:
        row = [f"  {m:<14}"] + [f"{_spread(times[py, m])}" for py in pythons]
        if len(pythons) == 2:
            ratio = statistics.median(times[pythons[1], m]) / statistics.median(times[pythons[0], m])
            row.append(f"the other takes {ratio:.2f}x as long")
        print("   ".join(row))
    return 0


if __name__ == "__main__":
    sys.exit(main())
