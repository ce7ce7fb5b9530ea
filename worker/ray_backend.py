"""Trials as detached, named Ray actors: the controller's only contact with Ray.

Why an actor per attempt rather than a task: the controller must be able to *poll* a trial
(progress, latest metrics), *stop* it (cooperatively, then by force) and *find it again* after the
controller itself restarted. A named, detached actor gives all three: `attach(name)` looks it up
in the cluster, so a controller that was SIGKILLed re-attaches to trials that kept running on a
persistent cluster (`RAY_ADDRESS`). With the embedded local Ray the Ray processes die with the
controller; then `attach` finds nothing and the controller resubmits from the checkpoint.

The actor reserves ``num_cpus`` (and ``num_gpus``, ``memory``) for its whole life, so the number of trials
running at once is bounded by the cluster's resources: everything queued is submitted, and Ray
starts each actor when its resources free up. A finished actor keeps its final state for
``linger_s`` so the controller can collect it, then exits by itself (the result is in MLflow too).

Ray starts worker processes at niceness 15 (``RAY_worker_niceness``), below the controller's: on
a laptop, training takes the CPU the controller's API leaves idle.

GPUs: Ray gives an actor that reserves GPUs their ids in ``CUDA_VISIBLE_DEVICES``. What an actor
that reserves none sees has changed between Ray versions (Ray >= 2.48 leaves the variable alone
unless ``RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=1``: the actor then sees every GPU of its node), so
every trial's actor is started with that variable set (`ACTOR_ENV`) and, in case a Ray ignores
it, the actor hides the node's GPUs itself when it reserved none. A trial therefore sees exactly
the GPUs it reserved, and its device is chosen against that reservation (`condt.devices`).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

from condt.records import TrialSpec, TrialState
from condt.settings import set_environment
from worker.settings import get_worker_settings
from worker.trial import TrialRunner

NAMESPACE = "condt"
log = logging.getLogger(__name__)
# Ray's own switch, set for every trial's actor rather than left to its default: an actor that
# reserves no GPU gets CUDA_VISIBLE_DEVICES="" (none of its node's GPUs)
ACTOR_ENV = {"RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO": "1"}


class WorkerLost(RuntimeError):
    """The actor (its process or its node) died before it reported a final state."""


class EmbeddedRayFailed(RuntimeError):
    """The embedded local Ray could not start: retrying will not help, the cause must be fixed."""


class EmbeddedRayTimeout(RuntimeError):
    """The embedded Ray's node was too slow to register (a busy machine): worth trying again."""


# Ray waits a fixed 30 s for a new node's raylet to register with its GCS (ray/_private/node.py)
# and then raises; on a loaded machine (2 cores and a test suite beside it) that wait can run out
# while everything is fine but slow. The half-started node's processes are killed (Ray leaves
# them running under the driver) and the start is tried again; after EMBEDDED_START_TRIES the
# scheduler keeps retrying every 5 s, saying so, rather than giving up.
EMBEDDED_START_TRIES = 2


def is_start_timeout(exc: BaseException) -> bool:
    """Ray's "timed out during startup": the node was slow to register, not broken."""
    return "timed out during startup" in str(exc)


def _shutdown_quietly(ray) -> None:
    try:
        ray.shutdown()
    except Exception:  # noqa: BLE001 - a half-started Ray: clearing what there is
        log.debug("ray.shutdown after a failed start", exc_info=True)


def _descendant_processes() -> list[Any]:
    """This process's descendants as `psutil.Process` objects (any OS psutil supports)."""
    import psutil

    try:
        return psutil.Process().children(recursive=True)
    except psutil.Error:
        return []


def descendants() -> set[int]:
    """The pids of this process's descendants (empty where there is none)."""
    return {p.pid for p in _descendant_processes()}


def _kill_new_descendants(before: set[int]) -> int:
    """SIGKILL the processes a failed start left (descendants that were not there before it).
    psutil checks a process's start time before signalling it, so a pid reused meanwhile is
    left alone."""
    import psutil

    killed = 0
    for proc in _descendant_processes():
        if proc.pid in before:
            continue
        try:
            proc.kill()  # SIGKILL (TerminateProcess on Windows)
            killed += 1
        except psutil.Error:  # gone meanwhile
            pass
    return killed


class TrialActor:
    """The Ray actor's class (wrapped with `ray.remote` at submission): a `TrialRunner` plus the
    node it runs on, and an exit `linger_s` seconds after the trial ends. The trial is told the
    GPUs Ray reserved for it; one that reserved none is shown none."""

    def __init__(self, spec: TrialSpec, linger_s: float = 600.0) -> None:
        import socket

        import psutil
        import ray

        context = ray.get_runtime_context()
        self.node = f"{socket.gethostname()}/{context.get_node_id()[:12]}"
        self.linger_s = linger_s
        gpus = float(context.get_assigned_resources().get("GPU", 0.0))
        if not gpus:  # before torch meets CUDA in this process
            set_environment({"CUDA_VISIBLE_DEVICES": ""})
        # the process Ray started for this actor once it could place it: the trial's start
        self.runner = TrialRunner(spec, on_done=self._linger, gpus_reserved=gpus,
                                  started_at=psutil.Process().create_time())

    def poll(self) -> tuple[TrialState, str]:
        return self.runner.poll(), self.node

    def cancel(self) -> None:
        self.runner.cancel()

    def _linger(self, state: TrialState) -> None:
        timer = threading.Timer(self.linger_s, os._exit, args=(0,))
        timer.daemon = True
        timer.start()


@dataclass
class TrialHandle:
    name: str
    actor: Any  # ray.actor.ActorHandle
    poll_ref: Any = None  # the poll in flight, if any
    node: str | None = None  # "<hostname>/<ray node id>" of the actor
    poll_sent_at: float | None = None  # time.monotonic() when the poll in flight was sent

    def poll_waiting_s(self) -> float:
        """How long the poll in flight has been waiting for its answer (0: none in flight)."""
        return 0.0 if self.poll_sent_at is None else time.monotonic() - self.poll_sent_at


class RayBackend:
    """Connects to Ray (embedded local cluster or `address`) and runs `TrialActor`s."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 namespace: str = NAMESPACE, linger_s: float = 600.0) -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.namespace = namespace
        self.linger_s = linger_s
        self._owns_ray = False
        self._actor_class: Any = None

    # -- connection --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Join the cluster at `address`, or start the embedded one. An embedded Ray that cannot
        start raises `EmbeddedRayFailed` with the cause and what to do; a cluster that cannot be
        reached raises Ray's own error (it may come back: the caller retries)."""
        import ray

        if ray.is_initialized():  # e.g. a test's cluster, or a host program's
            return
        if self.address:
            ray.init(address=self.address, namespace=self.namespace, log_to_driver=False)
        else:
            # loopback only, with Ray's own auth default (token auth since Ray 2.59: ray.init()
            # writes ~/.ray/auth_token, and the processes it starts read it), so nothing depends
            # on when `ray` was imported or which RAY_AUTH_MODE the environment had then
            before = descendants()
            for attempt in range(1, EMBEDDED_START_TRIES + 1):
                try:
                    ray.init(num_cpus=self.num_cpus, include_dashboard=False,
                             _node_ip_address="127.0.0.1", namespace=self.namespace, log_to_driver=False)
                    break
                except Exception as exc:
                    if not is_start_timeout(exc):
                        self._start_failed(exc)
                    _shutdown_quietly(ray)
                    killed = _kill_new_descendants(before)
                    log.warning("the embedded Ray's node did not register within Ray's 30 s (attempt "
                                "%d of %d; the machine is busy): %d processes of the half-started "
                                "node stopped", attempt, EMBEDDED_START_TRIES, killed)
                    if attempt == EMBEDDED_START_TRIES:
                        raise EmbeddedRayTimeout(
                            f"the embedded Ray did not start within Ray's 30 s, {attempt} times: "
                            "this machine is too busy for it just now") from exc
        self._owns_ray = True

    @staticmethod
    def _start_failed(exc: Exception) -> None:
        tmp = get_worker_settings().ray_tmpdir
        raise EmbeddedRayFailed(
            f"the embedded Ray did not start ({type(exc).__name__}: {_first_line(exc)}). "
            f"Ray keeps its sockets and logs under RAY_TMPDIR ({tmp}): it must be a "
            "writable directory with free space; its session logs there say more. Or set "
            "RAY_ADDRESS to a running Ray cluster.") from exc

    def shutdown(self) -> None:
        import ray

        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    @property
    def connected(self) -> bool:
        import ray

        return ray.is_initialized()

    def describe(self) -> dict[str, Any]:
        """For /api/health: where Ray is and what it has."""
        import ray

        if not ray.is_initialized():
            return {"connected": False, "address": self.address or "embedded"}
        return {"connected": True, "address": self.address or "embedded",
                "resources": {k: v for k, v in ray.cluster_resources().items() if "node:" not in k},
                "available": {k: v for k, v in ray.available_resources().items() if "node:" not in k}}

    def cluster_resources(self) -> dict[str, float]:
        import ray

        return dict(ray.cluster_resources())

    # -- trials ------------------------------------------------------------------------------------
    def submit(self, name: str, spec: TrialSpec, num_cpus: int = 1, num_gpus: float = 0,
               memory: int | None = None) -> TrialHandle:
        """Start the trial's actor once Ray can reserve `num_cpus`, `num_gpus` (a fraction shares
        a GPU) and `memory` bytes (None: no reservation) for it."""
        import ray

        if self._actor_class is None:
            self._actor_class = ray.remote(TrialActor)
        reserve: dict[str, Any] = {"num_cpus": num_cpus, "num_gpus": num_gpus}
        if memory is not None:
            reserve["memory"] = memory
        actor = self._actor_class.options(
            name=name, namespace=self.namespace, lifetime="detached", max_restarts=0,
            max_concurrency=2, runtime_env={"env_vars": dict(ACTOR_ENV)}, **reserve,
        ).remote(spec, self.linger_s)
        return TrialHandle(name, actor)

    def attach(self, name: str) -> TrialHandle | None:
        """The live actor named `name`, or None when it is gone (or never started)."""
        import ray

        try:
            return TrialHandle(name, ray.get_actor(name, namespace=self.namespace))
        except ValueError:
            return None

    def live_names(self) -> set[str]:
        import ray

        return set(ray.util.list_named_actors(all_namespaces=False))

    def poll(self, handle: TrialHandle) -> TrialState | None:
        """The trial's state if a poll has come back since the last call, else None (it is still
        waiting for resources, or busy). Raises `WorkerLost` when the actor died."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError

        if handle.poll_ref is None:
            handle.poll_ref = handle.actor.poll.remote()
            handle.poll_sent_at = time.monotonic()
        ready, _ = ray.wait([handle.poll_ref], timeout=0)
        if not ready:
            return None
        ref, handle.poll_ref, handle.poll_sent_at = handle.poll_ref, None, None
        try:
            state, handle.node = ray.get(ref)
        except ActorUnavailableError:  # transient (a network blip): ask again next time
            return None
        except RayActorError as exc:
            raise WorkerLost(_first_line(exc)) from exc
        return state

    def cancel(self, handle: TrialHandle) -> None:
        """Cooperative stop: the trial checkpoints at its next check and ends `cancelled`."""
        handle.actor.cancel.remote()

    def kill(self, handle: TrialHandle) -> None:
        import ray

        try:
            ray.kill(handle.actor, no_restart=True)
        except Exception as exc:  # already gone
            log.debug("kill %s: %s", handle.name, exc)

    def kill_named(self, name: str) -> None:
        handle = self.attach(name)
        if handle is not None:
            self.kill(handle)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
