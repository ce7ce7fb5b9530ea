"""A real Ray cluster on this machine, for tests/cluster (`Cluster`): a head and two worker
nodes started by `ray start` as separate processes (loopback, their own ports and temp dir, token
auth on as in production), an `mlflow server` with its own backend store and artifact root,
PostgreSQL for the service's state (where installed; else SQLite, saying so), and `condt serve`
joined to them through `RAY_ADDRESS`, `MLFLOW_TRACKING_URI=http://...` and `CONDT_DATABASE_URL`.
`start_own_home_node` adds a node with a data home of its own, which cannot see the controller's
(`run_pinned_trial` runs one trial there).

Everything is found and stopped by what it was started with (the cluster's own temp dir), never
by `ray stop`, which would stop every Ray on the machine.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def _children(pid: int) -> list[int]:
    """Every descendant of `pid`, from /proc."""
    parents: dict[int, int] = {}
    for p in _pids():
        try:
            parents[p] = int(Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    out, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        kids = [p for p, pp in parents.items() if pp == parent]
        out.extend(kids)
        frontier.extend(kids)
    return out


def _kill(pids: list[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def wait_for(probe: Callable[[], Any], timeout: float, what: str, interval: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = probe()
        except httpx.HTTPError as exc:
            last = exc
        else:
            if last:
                return last
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}; last: {last!r}")


def can_hide() -> bool:
    """Whether this process may start a node in a mount namespace of its own (root, or
    CAP_SYS_ADMIN, and `unshare`)."""
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "--mount", "true"], capture_output=True).returncode == 0


# run by `Cluster.run_pinned_trial` in a process of its own, Ray's driver: RayBackend.submit
# reserves CPUs, GPUs and memory only, so the actor class it starts is given the custom resource
_PINNED_DRIVER = """
import json, sys, time
import ray
from condt.config import RunConfig
from condt.records import TrialSpec
from worker.ray_backend import RayBackend, RunnerActor

args = json.loads(sys.argv[1])
backend = RayBackend(address=args["address"], linger_s=30)
backend.connect()
backend._runner_class = ray.remote(resources={args["resource"]: 1})(RunnerActor)
config = RunConfig(variant="dt", dataset="hopper-medium", seed=7).with_overrides(args["config"])
spec = TrialSpec(key=args["key"], config=config, checkpoint_dir=args["checkpoint_dir"], num_cpus=1,
                 env={"MLFLOW_TRACKING_URI": args["tracking_uri"]})
handle = backend.submit(args["key"], spec, num_cpus=0)
deadline = time.monotonic() + args["timeout"]
state = None
while time.monotonic() < deadline and not (state is not None and state.done):
    state = backend.poll(handle) or state
    time.sleep(0.5)
if state is None or not state.done:
    sys.exit(f"the trial did not end within {args['timeout']} s: {state}")
backend.kill(handle)
backend.shutdown_runners()  # its node's resource back now, not after the runner's idle time
print(json.dumps({"phase": state.phase, "error": state.error, "node": handle.node,
                  "mlflow_run_id": state.mlflow_run_id, "step": state.step,
                  "embeddings": bool(state.outcome and state.outcome.embeddings)}))
"""


class Cluster:
    """The processes of one test cluster and the verbs the fault tests need."""

    def __init__(self, home: Path, temp: Path, database_url: str) -> None:
        self.home, self.temp = home, temp
        self.head_port = free_port()
        self.mlflow_port, self.api_port = free_port(), free_port()
        self.env = {k: v for k, v in os.environ.items()
                    if not k.startswith(("CONDT_", "MLFLOW_TRACKING", "RAY_"))}
        self.env.update(
            CONDT_HOME=str(home), MINARI_DATASETS_PATH=str(home / "datasets"), HF_HUB_OFFLINE="1",
            MLFLOW_DISABLE_TELEMETRY="true", RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1",
            # token auth, as a production cluster has it: every process gets the same token
            # before it imports ray
            RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_urlsafe(24),
            RAY_ADDRESS=f"127.0.0.1:{self.head_port}", PYTHONPATH=str(ROOT),
            MLFLOW_TRACKING_URI=f"http://127.0.0.1:{self.mlflow_port}",
            CONDT_DATABASE_URL=database_url, CONDT_POLL_INTERVAL_S="0.3", CONDT_WORKER_LINGER_S="60",
            CONDT_CHECKPOINT_ROOT=str(home / "shared-checkpoints"), CONDT_MLFLOW_WAIT_S="300")
        self.nodes: dict[str, int] = {}  # name -> node manager port
        self.mlflow: subprocess.Popen | None = None
        self.controller: subprocess.Popen | None = None
        self.base = f"http://127.0.0.1:{self.api_port}"
        self.logs = home / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)

    # -- Ray ---------------------------------------------------------------------------------
    def _ray(self, *args: str, env: dict[str, str] | None = None, hide: Path | None = None) -> None:
        """`ray start` with `args`; `hide`: in a mount namespace of its own where an empty,
        read-only tmpfs covers that folder, for the node and every process it starts."""
        command = [str(BIN / "ray"), "start", *args, "--disable-usage-stats"]
        if hide is not None:
            command = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
                       'mount -t tmpfs -o ro,size=64k condt-hidden "$0" && exec "$@"', str(hide), *command]
        out = subprocess.run(command, env=env or self.env, capture_output=True, text=True, timeout=120,
                             cwd=ROOT)
        if out.returncode != 0:
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{out.stdout[-2000:]}\n"
                               f"{out.stderr[-2000:]}")

    def start_head(self) -> None:
        # no CPUs on the head: trials run on the worker nodes, so losing one never loses the head
        self._ray("--head", "--node-ip-address=127.0.0.1", f"--port={self.head_port}", "--num-cpus=0",
                  "--include-dashboard=false", f"--temp-dir={self.temp}",
                  f"--ray-client-server-port={free_port()}")

    def start_node(self, name: str, num_cpus: int = 1, resources: dict[str, float] | None = None,
                   env: dict[str, str] | None = None, hide: Path | None = None) -> None:
        port = free_port()
        extra = [f"--resources={json.dumps(resources)}"] if resources else []
        self._ray(f"--address=127.0.0.1:{self.head_port}", "--node-ip-address=127.0.0.1",
                  f"--num-cpus={num_cpus}", f"--node-manager-port={port}",
                  f"--object-manager-port={free_port()}", *extra, env=env, hide=hide)
        self.nodes[name] = port

    def start_own_home_node(self, name: str, home: Path, resource: str) -> bool:
        """A node whose data home is `home` (its `CONDT_HOME`, checkpoints and MLflow wait there),
        with no CPUs (no sweep's trial lands on it) and one unit of the custom Ray resource
        `resource` (what `run_pinned_trial` asks for). Where this process may make a mount
        namespace (root), the node cannot see the controller's home at all: True; else it only
        has a home of its own to write to: False."""
        env = {**self.env, "CONDT_HOME": str(home), "MINARI_DATASETS_PATH": str(home / "datasets"),
               "CONDT_CHECKPOINT_ROOT": str(home / "checkpoints"), "CONDT_MLFLOW_WAIT_S": "60"}
        hidden = can_hide()
        self.start_node(name, num_cpus=0, resources={resource: 1}, env=env,
                        hide=self.home if hidden else None)
        return hidden

    def node_id(self, name: str) -> str | None:
        """The Ray node id of the node started as `name`."""
        port = self.nodes.get(name)
        return next((node for node, pid in self.raylets().items()
                     if f"--node_manager_port={port}" in _cmdline(pid)), None)

    def run_pinned_trial(self, resource: str, key: str, config: dict[str, Any], checkpoint_dir: Path,
                         timeout: float) -> dict[str, Any]:
        """One trial, run as the scheduler runs it (`RayBackend.submit`: a detached, named
        `RunnerActor`) from a driver process of its own, on the node that has the custom Ray
        resource `resource`; its final state. The service has no way to ask for a custom
        resource, hence this driver. The spec names the tracking URI but not the controller's
        `CONDT_HOME` (which the scheduler forwards, for nodes that share it): the node's own."""
        args = {"address": self.env["RAY_ADDRESS"], "tracking_uri": self.env["MLFLOW_TRACKING_URI"],
                "resource": resource, "key": key, "config": config,
                "checkpoint_dir": str(checkpoint_dir), "timeout": timeout}
        out = subprocess.run([sys.executable, "-c", _PINNED_DRIVER, json.dumps(args)], env=self.env,
                             capture_output=True, text=True, timeout=timeout + 120, cwd=ROOT)
        if out.returncode != 0:
            raise AssertionError(f"the pinned trial's driver failed:\n{out.stdout[-3000:]}\n"
                                 f"{out.stderr[-3000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])

    def raylets(self) -> dict[str, int]:
        """node id -> raylet pid, for this cluster's raylets."""
        out = {}
        for pid in _pids():
            cmd = _cmdline(pid)
            if cmd and cmd[0].endswith("/raylet") and any(str(self.temp) in a for a in cmd):
                node = next((a.split("=", 1)[1] for a in cmd if a.startswith("--node_id=")), None)
                if node:
                    out[node] = pid
        return out

    def raylet_of(self, node_id: str) -> int | None:
        """The raylet of a node, by its id or a prefix of it (the service shows 12 characters)."""
        found = [pid for node, pid in self.raylets().items() if node.startswith(node_id)]
        return found[0] if len(found) == 1 else None

    def kill_node(self, node_id: str) -> None:
        """SIGKILL a node's raylet and everything it started (its workers: the trial's process)."""
        raylet = self.raylet_of(node_id)
        assert raylet is not None, f"no raylet of node {node_id} in {self.raylets()}"
        _kill([raylet, *_children(raylet)])
        self.nodes = {n: p for n, p in self.nodes.items()
                      if not any(f"--node_manager_port={p}" in a for a in _cmdline(raylet))}

    def stop_ray(self) -> None:
        _kill([pid for pid in _pids() if any(str(self.temp) in a for a in _cmdline(pid))])

    # -- MLflow ------------------------------------------------------------------------------
    def start_mlflow(self) -> None:
        store = self.home / "mlflow-server"
        store.mkdir(exist_ok=True)
        log = open(self.logs / "mlflow.log", "a")
        self.mlflow = subprocess.Popen(
            [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{store / 'mlflow.db'}",
             "--artifacts-destination", str(store / "artifacts"), "--serve-artifacts",
             "--host", "127.0.0.1", "--port", str(self.mlflow_port), "--workers", "1"],
            env={**self.env, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True, cwd=self.home)
        wait_for(lambda: httpx.get(f"http://127.0.0.1:{self.mlflow_port}/health", timeout=2).status_code
                 == 200, 90, "the MLflow server")

    def stop_mlflow(self) -> None:
        if self.mlflow is not None and self.mlflow.poll() is None:
            os.killpg(self.mlflow.pid, signal.SIGKILL)
            self.mlflow.wait(timeout=30)

    # -- the controller ----------------------------------------------------------------------
    def start_controller(self) -> None:
        log = open(self.logs / "serve.log", "a")
        self.controller = subprocess.Popen(
            [sys.executable, "-m", "lab", "serve", "--host", "127.0.0.1", "--port", str(self.api_port)],
            env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)

        def up() -> bool:
            if self.controller.poll() is not None:
                raise RuntimeError(f"condt serve exited:\n{(self.logs / 'serve.log').read_text()[-3000:]}")
            health = httpx.get(f"{self.base}/api/health", timeout=5).json()
            return health["scheduler"].get("state") == "running" and health["scheduler"]["ray"].get(
                "resources", {}).get("CPU", 0) >= 2

        wait_for(up, 120, "the controller to join the cluster")

    def kill_controller(self) -> None:
        """SIGKILL, the API and its scheduler child alike."""
        if self.controller is not None and self.controller.poll() is None:
            kids = _children(self.controller.pid)
            os.kill(self.controller.pid, signal.SIGKILL)
            self.controller.wait(timeout=30)
            _kill(kids)

    def stop_controller(self) -> None:
        if self.controller is not None and self.controller.poll() is None:
            self.controller.send_signal(signal.SIGINT)
            try:
                self.controller.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill_controller()

    # -- the API -----------------------------------------------------------------------------
    def get(self, path: str) -> Any:
        return httpx.get(self.base + path, timeout=30).json()

    def post(self, path: str, body: dict | None = None) -> httpx.Response:
        return httpx.post(self.base + path, json=body, timeout=30)


