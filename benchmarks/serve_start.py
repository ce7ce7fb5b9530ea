"""How long `condt serve` takes to be usable on a fresh $CONDT_HOME: seconds from the process start
to `/api/health` answering, and to its scheduler reporting "running" (the embedded Ray up). Each
repetition starts a new service on a free loopback port and kills its process group after.

    .venv/bin/python benchmarks/serve_start.py [--reps 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time

import httpx
from common import cpu_header


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_once(timeout_s: float = 300.0) -> tuple[float, float]:
    """(seconds to the API's first answer, seconds to the scheduler running)."""
    home = tempfile.mkdtemp(prefix="serve-start-")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("CONDT_", "RAY_ADDRESS", "MLFLOW_TRACKING"))}
    env.update(CONDT_HOME=home, RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true",
               HF_HUB_OFFLINE="1")
    port = _free_port()
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "lab", "serve", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    answered = None
    try:
        while time.monotonic() - t0 < timeout_s:
            if proc.poll() is not None:
                raise RuntimeError(f"condt serve exited ({proc.returncode})")
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=2).json()
                answered = answered or time.monotonic() - t0
                if health["scheduler"]["state"] == "running":
                    return answered, time.monotonic() - t0
            except (httpx.HTTPError, KeyError, ValueError):
                pass
            time.sleep(0.1)
        raise RuntimeError(f"the scheduler was not running after {timeout_s:.0f} s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    print(cpu_header())
    api, sched = zip(*(start_once() for _ in range(args.reps)), strict=True)
    for name, xs in (("API answers", api), ("scheduler running", sched)):
        print(f"{name}: {min(xs):.1f} / {statistics.median(xs):.1f} / {max(xs):.1f} s (min / median / max "
              f"of {args.reps})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
