"""Load on the controller: N concurrent clients poll one sweep's status for a while.

Starts a real `condt serve` (its own $CONDT_HOME and database, loopback only), submits a sweep of
the five variants x 4 seeds (20 runs), then runs N asyncio clients that each GET
/api/sweeps/{id} in a loop, waiting `--interval` seconds between polls (a dashboard polls every
second or so; the clients start at random moments within the first interval; 0 means as fast as
the server answers, all at once). Prints p50/p90/p99/max latency, the
request rate and the errors, and stops the server.

    .venv/bin/python benchmarks/service_load.py                     # 200 clients, 60 s, 1 s polls
    .venv/bin/python benchmarks/service_load.py --interval 0        # saturation
    .venv/bin/python benchmarks/service_load.py --busy              # while the sweep trains on Ray

Without --busy the scheduler is off (CONDT_SCHEDULER=0): the numbers are the API's own. With
--busy the sweep really runs (the embedded Ray trains two runs at a time on this machine's two
cores), so the API competes with training for CPU, as it does in use. --busy measures two
controllers one after the other: the scheduler in its own process (`condt serve`'s default) and,
as the peer, in a thread of the API's process (CONDT_SCHEDULER_PROCESS=0). Each line gives the
latencies and the training throughput meanwhile (steps/s summed over the sweep's runs).

    .venv/bin/python benchmarks/service_load.py --busy --scheduler process   # one of the two
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from common import cpu_header

CONFIG = {"model": {"embed_dim": 32, "n_layer": 1, "context_length": 5},
          "train": {"steps": 3000, "log_every": 10, "batch_size": 16},
          "contrastive": {"batch_size": 8, "num_buckets": 8},
          "eval": {"episodes": 1, "every": 0, "max_steps": 50}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"},
                                 method="POST" if body is not None else "GET")
    with urllib.request.urlopen(req, timeout=60) as resp:
        return json.loads(resp.read())


def start_server(home: Path, busy: bool, scheduler: str = "process") -> tuple[subprocess.Popen, str]:
    port = _free_port()
    env = {**os.environ, "CONDT_HOME": str(home), "CONDT_SCHEDULER": "1" if busy else "0",
           "CONDT_SCHEDULER_PROCESS": "1" if scheduler == "process" else "0",
           "CONDT_DATABASE_URL": f"sqlite:///{home / f'service-{scheduler}.db'}",
           "RAY_USAGE_STATS_ENABLED": "0",
           "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop("RAY_ADDRESS", None)
    env.pop("CONDT_API_TOKEN", None)
    proc = subprocess.Popen([sys.executable, "-m", "lab", "serve", "--port", str(port)], env=env,
                            stdout=open(home / "server.log", "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            _get(f"{url}/api/health")
            return proc, url
        except OSError:
            if proc.poll() is not None:
                raise SystemExit(f"the server exited; see {home / 'server.log'}") from None
            time.sleep(0.3)
    raise SystemExit("the server did not come up in 90 s")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # whatever Ray left in the server's process group
    except ProcessLookupError:
        pass


async def _client(session, url: str, stop_at: float, interval: float, latencies: list[float],
                  errors: dict[str, int]) -> None:
    import aiohttp

    if interval:  # clients that opened their page at different moments, not in lockstep
        await asyncio.sleep(random.uniform(0, interval))
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        try:
            async with session.get(url) as resp:
                await resp.read()
                if resp.status != 200:
                    errors[f"HTTP {resp.status}"] = errors.get(f"HTTP {resp.status}", 0) + 1
                else:
                    latencies.append(time.perf_counter() - t0)
        except (aiohttp.ClientError, asyncio.TimeoutError, OSError) as exc:
            errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
        if interval:
            await asyncio.sleep(max(0.0, interval - (time.perf_counter() - t0)))


async def load(url: str, clients: int, seconds: float, interval: float) -> dict:
    import aiohttp

    latencies: list[float] = []
    errors: dict[str, int] = {}
    connector = aiohttp.TCPConnector(limit=clients)
    timeout = aiohttp.ClientTimeout(total=30)
    async with aiohttp.ClientSession(connector=connector, timeout=timeout) as session:
        stop_at = time.monotonic() + seconds
        t0 = time.monotonic()
        await asyncio.gather(*(_client(session, url, stop_at, interval, latencies, errors)
                               for _ in range(clients)))
        elapsed = time.monotonic() - t0
    lat = sorted(latencies)

    def pct(p: float) -> float:
        return 1000 * lat[min(len(lat) - 1, int(p * len(lat)))] if lat else float("nan")

    return {"clients": clients, "seconds": round(elapsed, 1), "interval_s": interval,
            "requests": len(lat) + sum(errors.values()), "ok": len(lat), "errors": errors,
            "rps": round(len(lat) / elapsed, 1), "p50_ms": round(pct(0.50), 1),
            "p90_ms": round(pct(0.90), 1), "p99_ms": round(pct(0.99), 1),
            "max_ms": round(1000 * lat[-1], 1) if lat else None,
            "mean_ms": round(1000 * statistics.fmean(lat), 1) if lat else None}


def measure(home: Path, args: argparse.Namespace, scheduler: str) -> dict:
    """One controller: submit the sweep, poll it with the clients, note the training meanwhile."""
    proc, url = start_server(home, args.busy, scheduler)
    try:
        sweep = _get(f"{url}/api/sweeps", {
            "name": "load test", "variants": ["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"],
            "datasets": ["hopper-medium"], "seeds": [0, 1, 2, 3], "config": CONFIG})
        target = f"{url}/api/sweeps/{sweep['id']}"
        if args.busy:  # until both trials train, so the window sees steady training
            deadline = time.monotonic() + 120
            while (sum(r["status"] == "running" and r["step"] > 0 for r in _get(target)["runs"]) < 2
                   and time.monotonic() < deadline):
                time.sleep(1)
        size = len(urllib.request.urlopen(target).read())
        print(f"polling {target} ({len(sweep['runs'])} runs, {size} bytes) with {args.clients} "
              f"clients for {args.seconds:.0f} s, {args.interval:g} s between polls"
              f"{f', sweep training, scheduler in a {scheduler}' if args.busy else ''} ...", flush=True)
        steps_before, t_before = sum(r["step"] for r in _get(target)["runs"]), time.monotonic()
        result = asyncio.run(load(target, args.clients, args.seconds, args.interval))
        t0 = time.perf_counter()
        final = _get(target)
        result["after_load_ms"] = round(1000 * (time.perf_counter() - t0), 1)
        steps = sum(r["step"] for r in final["runs"]) - steps_before
    finally:
        stop_server(proc)
    return result | {"busy": args.busy, "scheduler": scheduler if args.busy else None,
                     "response_bytes": size, "sweep_status_after": final["status"],
                     "runs_progressed": sum(1 for r in final["runs"] if r["step"] > 0),
                     "train_steps_per_s": round(steps / (time.monotonic() - t_before), 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between a client's polls")
    parser.add_argument("--busy", action="store_true", help="let the sweep train on Ray meanwhile")
    parser.add_argument("--scheduler", choices=["process", "thread", "both"], default="both",
                        help="with --busy: where the scheduler runs (both: ours, then the peer)")
    args = parser.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers

    modes = (["process", "thread"] if args.scheduler == "both" else [args.scheduler]) if args.busy else ["-"]
    results = []
    with tempfile.TemporaryDirectory(prefix="condt-load-") as tmp:
        home = Path(tmp)
        if args.busy:  # a small real dataset for the sweep to train on
            os.environ["CONDT_HOME"] = str(home)
            from common import rollout_dataset

            from condt.data.store import save_dataset

            ds = rollout_dataset()
            ds.source = "generated:load-benchmark"
            save_dataset(ds)
        for mode in modes:
            result = measure(home, args, mode)
            results.append(result)
            where = f"scheduler in a {mode}: " if args.busy else ""
            training = f"  |  training {result['train_steps_per_s']} steps/s" if args.busy else ""
            print(f"{where}p50 {result['p50_ms']} ms  p90 {result['p90_ms']} ms  p99 {result['p99_ms']} ms  "
                  f"max {result['max_ms']} ms  |  {result['rps']} req/s, {result['ok']} ok, "
                  f"errors: {result['errors'] or 'none'}{training}", flush=True)
    if len(results) == 2:
        ours, peer = results
        print(f"process vs thread: p99 {peer['p99_ms'] / ours['p99_ms']:.1f}x lower, training "
              f"throughput {ours['train_steps_per_s'] / peer['train_steps_per_s']:.2f}x")
    for result in results:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
