"""Load on the controller: N concurrent clients poll one sweep's status for a while.

Starts a real `condt serve` (its own $CONDT_HOME and database, loopback only), submits a sweep of
the five variants x 4 seeds (20 runs), then runs N asyncio clients that each GET
/api/sweeps/{id} in a loop, waiting `--interval` seconds between polls (a dashboard polls every
second or so; the clients start at random moments within the first interval; 0 means as fast as
the server answers, all at once). Prints p50/p90/p99/max latency, the request rate, the errors
and where the CPU went, and stops the server.

    .venv/bin/python benchmarks/service_load.py                     # 200 clients, 1 s polls
    .venv/bin/python benchmarks/service_load.py --interval 0        # saturation
    .venv/bin/python benchmarks/service_load.py --busy              # while the sweep trains on Ray

The clients run in a process of their own (the load generator), pinned to one CPU
(`--client-cpu`, default the last) at a lower priority than the API (`--client-nice`); its CPU
time is printed beside the API's, so its share of the machine is known. They act as browsers
do: they accept gzip and, with `--revalidate yes`, send the ETag of their last answer back in
If-None-Match (a 304 is a success). `--revalidate both` (the default) measures both kinds of
client in turn. Each client is one keep-alive HTTP/1.1 connection (`Http11`: a few dozen lines
over asyncio streams rather than aiohttp, which took several times the CPU per request).

Without --busy the scheduler is off (CONDT_SCHEDULER=0): the numbers are the API's own. With
--busy the sweep really runs (the embedded Ray trains two runs at a time on this machine's two
cores), so the API competes with training for CPU, as it does in use. The measurement is a
series of windows of `--window` seconds, polled and quiet in turn (quiet, polled, quiet, ...,
quiet), so each polled window's training rate (steps/s summed over the sweep's runs) is compared
with the quiet windows on either side of it: the ratio says what the pollers cost the trials.
--busy measures two controllers one after the other: the scheduler in its own process
(`condt serve`'s default) and, as the peer, in a thread of the API's process
(CONDT_SCHEDULER_PROCESS=0).

    .venv/bin/python benchmarks/service_load.py --busy --scheduler process   # one of the two
"""

from __future__ import annotations

import argparse
import asyncio
import gzip
import json
import os
import random
import resource
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

# Long enough that the first two runs (dt, no pre-training) train through every window.
CONFIG = {"model": {"embed_dim": 32, "n_layer": 1, "context_length": 5},
          "train": {"steps": 30000, "log_every": 10, "batch_size": 16},
          "contrastive": {"batch_size": 8, "num_buckets": 8},
          "eval": {"episodes": 1, "every": 0, "max_steps": 50}}
TICK = os.sysconf("SC_CLK_TCK")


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


def start_server(home: Path, busy: bool, scheduler: str = "process", source: Path | None = None,
                 python: str | None = None) -> tuple[subprocess.Popen, str]:
    """`condt serve` on a free loopback port; from the source tree `source` when given (e.g. an
    older commit's `git archive`, to compare against), else from this one; run by `python` (another
    environment's interpreter) when given, else by this one."""
    port = _free_port()
    env = {**os.environ, "CONDT_HOME": str(home), "CONDT_SCHEDULER": "1" if busy else "0",
           "CONDT_SCHEDULER_PROCESS": "1" if scheduler == "process" else "0",
           "CONDT_DATABASE_URL": f"sqlite:///{home / f'service-{scheduler}.db'}",
           "RAY_USAGE_STATS_ENABLED": "0",
           "MLFLOW_DISABLE_TELEMETRY": "true"}
    env.pop("RAY_ADDRESS", None)
    env.pop("CONDT_API_TOKEN", None)
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(source.resolve()), env.get("PYTHONPATH", "")])
    # `condt serve` lives in lab/ (the top floor); an older source tree has it in condt.cli
    entry = "lab" if (source is None or (source / "lab").is_dir()) else "condt.cli"
    proc = subprocess.Popen([python or sys.executable, "-m", entry, "serve", "--port", str(port)], env=env,
                            stdout=open(home / "server.log", "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True, cwd=source)  # `-m` looks in the cwd first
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


# -- where the CPU goes: /proc ------------------------------------------------------------------

def _stat(pid: int) -> tuple[int, int, float, int] | None:
    """(parent pid, session id, CPU seconds, niceness) of a process, or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return int(fields[1]), int(fields[3]), (int(fields[11]) + int(fields[12])) / TICK, int(fields[16])


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _autogroup(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/autogroup").read_text().strip()
    except OSError:
        return None


def controller_processes(server_pid: int) -> dict[int, str]:
    """The controller's processes by role: the API (`condt serve`), the scheduler process (its
    child, in a session of its own), the trials (`ray::RunnerActor`) and Ray's own services;
    all are in the server's session or in the scheduler's."""
    sessions = {server_pid}
    found: dict[int, str] = {}
    pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    for pid in pids:
        if "service.scheduler_process" in _cmdline(pid) and (st := _stat(pid)) and st[0] == server_pid:
            sessions.add(st[1])
            found[pid] = "scheduler"
    for pid in pids:
        st = _stat(pid)
        if st is None or st[1] not in sessions or pid in found:
            continue
        found[pid] = ("api" if pid == server_pid else
                      "trials" if _cmdline(pid).startswith("ray::RunnerActor") else "ray services")
    return found


class CpuMeter:
    """CPU seconds per role between `start()` and `stop()` (a process that started meanwhile
    counts from zero), and the whole machine's from /proc/stat."""

    def __init__(self, server_pid: int) -> None:
        self.server_pid = server_pid

    @staticmethod
    def _machine() -> float:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
        idle = int(fields[3]) + int(fields[4])
        return (sum(int(f) for f in fields[:8]) - idle) / TICK

    def _sample(self) -> dict[int, tuple[str, float]]:
        return {pid: (role, st[2]) for pid, role in controller_processes(self.server_pid).items()
                if (st := _stat(pid)) is not None}

    def start(self) -> None:
        self._t0, self._m0, self._s0 = time.monotonic(), self._machine(), self._sample()

    def stop(self) -> dict[str, float]:
        """CPU cores used per role (CPU seconds / wall seconds) over the window; 'machine' is
        every process on the machine, the controller's, the load generator's and others'."""
        elapsed = time.monotonic() - self._t0
        used: dict[str, float] = {}
        for pid, (role, cpu) in self._sample().items():
            before = self._s0.get(pid, (role, 0.0))[1]
            used[role] = used.get(role, 0.0) + cpu - before
        used["machine"] = self._machine() - self._m0
        return {role: round(cpu / elapsed, 3) for role, cpu in sorted(used.items())}


# -- the load generator (a process of its own) ---------------------------------------------------

class Http11:
    """A keep-alive HTTP/1.1 connection that GETs one path: the little a polling browser tab does
    (Accept-Encoding: gzip, the gzip decoded; If-None-Match with the last ETag, when asked), at a
    small part of aiohttp's CPU per request, so the load generator takes little from the machine
    it measures."""

    def __init__(self, url: str, revalidate: bool) -> None:
        parts = urllib.parse.urlsplit(url)
        self.host, self.port = parts.hostname, parts.port
        self.request = (f"GET {parts.path} HTTP/1.1\r\nHost: {parts.netloc}\r\n"
                        "Accept: application/json\r\nAccept-Encoding: gzip\r\n").encode()
        self.revalidate = revalidate
        self.tag: bytes | None = None
        self.reader = self.writer = None

    async def get(self) -> int:
        """One request; its status code (a 304 keeps the body the client already has)."""
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        tag = b"If-None-Match: " + self.tag + b"\r\n" if self.revalidate and self.tag else b""
        self.writer.write(self.request + tag + b"\r\n")
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split(b" ", 2)[1])
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            headers[name.strip().lower()] = value.strip()
        if b"content-length" not in headers and status not in (204, 304):
            raise ValueError(f"HTTP {status} without a Content-Length")
        body = await self.reader.readexactly(int(headers.get(b"content-length", b"0")))
        if headers.get(b"content-encoding") == b"gzip":
            body = gzip.decompress(body)
        if status in (200, 304):
            self.tag = headers.get(b"etag", self.tag)
        if headers.get(b"connection", b"").lower() == b"close":
            self.close()
        return status

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def _client(url: str, stop_at: float, interval: float, revalidate: bool,
                  latencies: list[float], codes: dict[int, int], errors: dict[str, int]) -> None:
    if interval:  # clients that opened their page at different moments, not in lockstep
        await asyncio.sleep(random.uniform(0, interval))
    conn = Http11(url, revalidate)
    while time.monotonic() < stop_at:
        t0 = time.perf_counter()
        try:
            async with asyncio.timeout(30):
                status = await conn.get()
            codes[status] = codes.get(status, 0) + 1
            if status in (200, 304):
                latencies.append(time.perf_counter() - t0)
            else:
                errors[f"HTTP {status}"] = errors.get(f"HTTP {status}", 0) + 1
        except (OSError, ValueError, asyncio.IncompleteReadError, asyncio.LimitOverrunError,
                TimeoutError) as exc:
            errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
            conn.close()
        if interval:
            await asyncio.sleep(max(0.0, interval - (time.perf_counter() - t0)))
    conn.close()


async def _load(url: str, clients: int, seconds: float, interval: float, revalidate: bool) -> dict:
    latencies: list[float] = []
    codes: dict[int, int] = {}
    errors: dict[str, int] = {}
    cpu0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
    await asyncio.gather(*(_client(url, t0 + seconds, interval, revalidate, latencies, codes, errors)
                           for _ in range(clients)))
    elapsed = time.monotonic() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
    return {"latencies": latencies, "codes": codes, "errors": errors, "seconds": elapsed,
            "generator_cpu": cpu / elapsed}


def generator_main(argv: list[str]) -> int:
    """`service_load.py --generator URL CLIENTS SECONDS INTERVAL REVALIDATE CPU NICE`: one
    window of load; prints its result as JSON."""
    url, clients, seconds, interval, revalidate, cpu, nice = argv
    if int(cpu) >= 0:
        os.sched_setaffinity(0, {int(cpu)})
    os.nice(int(nice))
    result = asyncio.run(_load(url, int(clients), float(seconds), float(interval), revalidate == "1"))
    print(json.dumps(result | {"cpus": sorted(os.sched_getaffinity(0)), "nice": os.nice(0),
                               "autogroup": _autogroup(os.getpid())}))
    return 0


def start_generator(url: str, args: argparse.Namespace, revalidate: bool) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--generator", url, str(args.clients),
                             str(args.window), str(args.interval), "1" if revalidate else "0",
                             str(args.client_cpu), str(args.client_nice)],
                            stdout=subprocess.PIPE, text=True)


# -- one controller -------------------------------------------------------------------------------

def _steps(target: str) -> tuple[int, float]:
    return sum(r["step"] for r in _get(target)["runs"]), time.monotonic()


def _pct(lat: list[float], p: float) -> float:
    return round(1000 * lat[min(len(lat) - 1, int(p * len(lat)))], 1) if lat else float("nan")


def summarise(windows: list[dict]) -> dict:
    """Latency percentiles over every polled window of one kind, and the training ratios."""
    lat = sorted(x for w in windows for x in w["latencies"])
    errors: dict[str, int] = {}
    codes: dict[str, int] = {}
    for w in windows:
        for k, v in w["errors"].items():
            errors[k] = errors.get(k, 0) + v
        for k, v in w["codes"].items():
            codes[str(k)] = codes.get(str(k), 0) + v
    seconds = sum(w["seconds"] for w in windows)
    ratios = [w["train_ratio"] for w in windows if w.get("train_ratio") is not None]
    return {"windows": len(windows), "seconds": round(seconds, 1), "ok": len(lat), "codes": codes,
            "errors": errors, "rps": round(len(lat) / seconds, 1) if seconds else 0.0,
            "p50_ms": _pct(lat, 0.50), "p90_ms": _pct(lat, 0.90), "p99_ms": _pct(lat, 0.99),
            "max_ms": round(1000 * lat[-1], 1) if lat else None,
            "mean_ms": round(1000 * statistics.fmean(lat), 1) if lat else None,
            "train_ratio": ([round(min(ratios), 3), round(statistics.median(ratios), 3),
                             round(max(ratios), 3)] if ratios else None),
            "cpu": {role: round(statistics.fmean(w["cpu"].get(role, 0.0) for w in windows), 3)
                    for role in sorted({r for w in windows for r in w["cpu"]})},
            "generator_cpu": round(statistics.fmean(w["generator_cpu"] for w in windows), 3)}


def measure(home: Path, args: argparse.Namespace, scheduler: str) -> dict:
    """One controller: submit the sweep, then quiet and polled windows in turn."""
    proc, url = start_server(home, args.busy, scheduler, args.source)
    try:
        sweep = _get(f"{url}/api/sweeps", {
            "name": "load test", "variants": ["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"],
            "datasets": ["hopper-medium"], "seeds": [0, 1, 2, 3], "config": CONFIG})
        target = f"{url}/api/sweeps/{sweep['id']}"
        if args.busy:  # until both trials train, so the windows see steady training
            deadline = time.monotonic() + 600
            while sum(r["status"] == "running" and r["step"] > 0 for r in _get(target)["runs"]) < 2:
                if time.monotonic() > deadline:
                    raise SystemExit("two trials did not start training within 10 minutes; the "
                                     f"machine's load is {os.getloadavg()[0]:.1f}")
                time.sleep(1)
            time.sleep(5)  # past the first steps' one-off costs
        size = len(urllib.request.urlopen(target).read())
        roles = controller_processes(proc.pid)
        groups = {role: _autogroup(pid) for pid, role in sorted(roles.items(), reverse=True)}
        trial_nice = sorted({st[3] for pid, role in roles.items() if role == "trials" and (st := _stat(pid))})
        kinds = {"both": [False, True], "no": [False], "yes": [True]}[args.revalidate]
        polled = [kinds[i % len(kinds)] for i in range(args.cycles * len(kinds))]
        plan = ["quiet", *[p for r in polled for p in (r, "quiet")]] if args.busy else polled
        print(f"polling {target} ({len(sweep['runs'])} runs, {size} bytes) with {args.clients} "
              f"clients, {args.interval:g} s between polls, in windows of {args.window:g} s: "
              f"{' '.join('quiet' if p == 'quiet' else 'etag' if p else 'plain' for p in plan)}"
              f"{f'; sweep training, scheduler in a {scheduler}' if args.busy else ''}", flush=True)
        meter = CpuMeter(proc.pid)
        windows: list[dict] = []
        for kind in plan:
            steps0, t0 = _steps(target)
            meter.start()
            if kind == "quiet":
                time.sleep(args.window)
                window: dict = {"kind": "quiet", "seconds": args.window}
            else:
                gen = start_generator(target, args, kind)
                out, _ = gen.communicate()
                window = json.loads(out.strip().splitlines()[-1]) | {"kind": "etag" if kind else "plain"}
            window["cpu"] = meter.stop()
            steps1, t1 = _steps(target)
            window["train_steps_per_s"] = round((steps1 - steps0) / (t1 - t0), 1)
            windows.append(window)
            lat = sorted(window.get("latencies", []))
            print(f"  window {len(windows)}/{len(plan)} {window['kind']}: training "
                  f"{window['train_steps_per_s']} steps/s" + (f", p99 {_pct(lat, 0.99)} ms" if lat else ""),
                  flush=True)
        final = _get(target)
    finally:
        stop_server(proc)
    for i, w in enumerate(windows):  # against the quiet windows either side
        if w["kind"] != "quiet" and args.busy:
            quiet = [windows[j]["train_steps_per_s"] for j in (i - 1, i + 1) if 0 <= j < len(windows)]
            w["train_ratio"] = (w["train_steps_per_s"] / statistics.fmean(quiet)
                                if quiet and statistics.fmean(quiet) > 0 else None)
    quiet = [w for w in windows if w["kind"] == "quiet"]
    result = {"busy": args.busy, "scheduler": scheduler if args.busy else None,
              "response_bytes": size, "sweep_status_after": final["status"],
              "runs_progressed": sum(1 for r in final["runs"] if r["step"] > 0),
              "autogroups": groups, "trial_nice": trial_nice,
              "generator": {k: next(w for w in windows if w["kind"] != "quiet").get(k)
                            for k in ("cpus", "nice", "autogroup")},
              "quiet_steps_per_s": [w["train_steps_per_s"] for w in quiet],
              "quiet_cpu": {role: round(statistics.fmean(w["cpu"].get(role, 0.0) for w in quiet), 3)
                            for role in sorted({r for w in quiet for r in w["cpu"]})} if quiet else None}
    for kind in ("plain", "etag"):
        if any(w["kind"] == kind for w in windows):
            mine = [w for w in windows if w["kind"] == kind]
            result[kind] = summarise(mine) | {"steps_per_s": [w["train_steps_per_s"] for w in mine]}
    return result


def _line(name: str, r: dict, busy: bool) -> str:
    codes = ", ".join(f"{v} x {k}" for k, v in sorted(r["codes"].items()))
    cpu = r["cpu"]
    training = (f"\n    training {r['steps_per_s']} steps/s, vs the quiet windows either side "
                f"{r['train_ratio'][0]:.3f} / {r['train_ratio'][1]:.3f} / {r['train_ratio'][2]:.3f} "
                f"(min / median / max)") if busy and r["train_ratio"] else ""
    return (f"  {name}: p50 {r['p50_ms']} ms  p90 {r['p90_ms']} ms  p99 {r['p99_ms']} ms  "
            f"max {r['max_ms']} ms  |  {r['rps']} req/s ({codes}), errors: {r['errors'] or 'none'}\n"
            f"    CPU cores: API {cpu.get('api', 0):.3f}, scheduler {cpu.get('scheduler', 0):.3f}, "
            f"trials {cpu.get('trials', 0):.3f}, Ray {cpu.get('ray services', 0):.3f}, "
            f"load generator {r['generator_cpu']:.3f}, whole machine {cpu.get('machine', 0):.3f}"
            f"{training}")


def main() -> int:
    if sys.argv[1:2] == ["--generator"]:
        return generator_main(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--window", type=float, default=15.0, help="seconds of each window")
    parser.add_argument("--cycles", type=int, default=2,
                        help="polled windows of each kind of client (with --busy, a quiet window "
                             "before and after each)")
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between a client's polls")
    parser.add_argument("--revalidate", choices=["yes", "no", "both"], default="both",
                        help="clients send If-None-Match with their last ETag (yes), never (no), "
                             "or both kinds in turn")
    parser.add_argument("--client-cpu", type=int, default=max(os.sched_getaffinity(0)),
                        help="the CPU the load generator is pinned to (-1: not pinned)")
    parser.add_argument("--client-nice", type=int, default=5, help="the load generator's niceness")
    parser.add_argument("--busy", action="store_true", help="let the sweep train on Ray meanwhile")
    parser.add_argument("--source", type=Path, default=None,
                        help="serve from this source tree instead (e.g. `git archive <commit> | tar "
                             "-x -C DIR`), to measure an older controller with the same clients")
    parser.add_argument("--scheduler", choices=["process", "thread", "both"], default="both",
                        help="with --busy: where the scheduler runs (both: ours, then the peer)")
    args = parser.parse_args()
    if args.source is not None and not (args.source / "service" / "app.py").is_file():
        parser.error(f"--source {args.source}: no service/app.py there; give the root of a source tree")
    for name in ("clients", "window", "cycles"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name} must be positive, got {getattr(args, name)}")
    from common import cpu_header  # not at the top: the load generator's process needs none of it

    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers
    print(f"load before: {os.getloadavg()[0]:.2f} (1 min), {os.getloadavg()[1]:.2f} (5 min); "
          f"{os.cpu_count()} CPUs; kernel.sched_autogroup_enabled = "
          f"{Path('/proc/sys/kernel/sched_autogroup_enabled').read_text().strip()}", flush=True)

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
            print(f"scheduler in a {mode}:" if args.busy else "API only:", flush=True)
            if args.busy:
                q = result["quiet_cpu"]
                print(f"  quiet: training {result['quiet_steps_per_s']} steps/s; CPU cores: API "
                      f"{q.get('api', 0):.3f}, scheduler {q.get('scheduler', 0):.3f}, trials "
                      f"{q.get('trials', 0):.3f}, Ray {q.get('ray services', 0):.3f}, whole machine "
                      f"{q.get('machine', 0):.3f}", flush=True)
            for kind, name in (("plain", "clients without If-None-Match"),
                               ("etag", "clients sending If-None-Match")):
                if kind in result:
                    print(_line(name, result[kind], args.busy), flush=True)
            print(f"  trials at nice {result['trial_nice']}; autogroups: {result['autogroups']}; "
                  f"load generator on CPUs {result['generator']['cpus']} at nice "
                  f"{result['generator']['nice']}", flush=True)
    if len(results) == 2:
        for kind in ("plain", "etag"):
            if kind in results[0]:
                ours, peer = results[0][kind], results[1][kind]
                print(f"process vs thread ({kind}): p99 {peer['p99_ms'] / ours['p99_ms']:.1f}x lower")
    print(f"load after: {os.getloadavg()[0]:.2f} (1 min)")
    for result in results:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
