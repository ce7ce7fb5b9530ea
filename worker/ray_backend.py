"""Trials on long-lived Ray actors (runners): the controller's only contact with Ray.

A runner is a detached, named Ray actor that reserves one trial's resources (``num_cpus``,
``num_gpus``, ``memory``: its *shape*) and runs trials of that shape one after another in the
same process. Its second and later trials find Python, torch, mlflow and condt imported, the
dataset mapped and `torch._dynamo` loaded: they start in about a second instead of the ten a
new process pays (docs/performance.md, a trial's start).

The controller still speaks of trials by name (``submit``, ``attach``, ``poll``, ``cancel``,
``kill``) and never of runners: the backend keeps the queue of trials waiting for a runner and
hands each to a free runner of its shape, in submission order.

* **How many runners.** Each trial waiting for a runner has one started for it unless one of its
  shape is already starting; Ray places a runner when the cluster can reserve its resources
  (with everything queued, as many as fit run at once, and a new node is used as it joins). A
  starting runner no waiting trial needs any more is stopped.
* **Order across shapes.** A free runner takes the oldest waiting trial of its shape, unless an
  older trial of another shape is still waiting: then it exits, so that its resources go to
  that one, as Ray's own queue would have done.
* **Idle runners** exit after ``idle_s`` with nothing to run (their reservation goes back to the
  cluster); a runner that no controller has called for ``linger_s`` exits by itself (its
  controller died: the trial's result is in MLflow too).
* **After a controller restart** (a persistent cluster, `RAY_ADDRESS`) the new backend finds its
  runners by name (``<owner>-runner-<id>``, `owner` naming the controller's instance) and asks
  each which trials it holds: `attach(name)` finds a trial that kept running. With the embedded
  local Ray the runners die with the controller, and the controller resubmits from the
  checkpoint.
* **Stopping a trial**: `cancel` asks it to stop at its next check (it checkpoints first);
  `kill` of a trial that still runs kills its runner's process (Ray gives its resources back);
  `kill` of a finished trial only forgets its final state (the runner goes on).

Ray starts worker processes at niceness 15 (``RAY_worker_niceness``), below the controller's: on
a laptop, training takes the CPU the controller's API leaves idle.

GPUs: Ray gives an actor that reserves GPUs their ids in ``CUDA_VISIBLE_DEVICES``. What an actor
that reserves none sees has changed between Ray versions (Ray >= 2.48 leaves the variable alone
unless ``RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO=1``: the actor then sees every GPU of its node), so
every runner is started with that variable set (`ACTOR_ENV`) and, in case a Ray ignores it, the
runner hides the node's GPUs itself when it reserved none. A trial therefore sees exactly the
GPUs its runner reserved, and its device is chosen against that reservation (`condt.devices`).
A runner's reservation never changes, so trials of one runner all see the same GPUs.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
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


# a runner's resources: (num_cpus, num_gpus, memory in bytes or None); trials of one shape share runners
Shape = tuple[int, float, "int | None"]
DISCOVER_TIMEOUT_S = 30.0  # how long a restarted controller waits for its runners to say what they hold
DISPATCH_EVERY_S = 0.25  # polls hand waiting trials to free runners at most this often


def shape_of(num_cpus: float, num_gpus: float, memory: int | None) -> Shape:
    return (int(num_cpus), float(num_gpus), None if memory is None else int(memory))


class RunnerActor:
    """The Ray actor's class (wrapped with `ray.remote` when the first runner starts): trials of one
    shape, one at a time, each a `TrialRunner` in a thread of this process. It keeps each ended
    trial's final state until the controller releases it (or `linger_s` passes), exits after
    `idle_s` with nothing to run and nothing to hand over, and after `linger_s` without a call."""

    def __init__(self, shape: Shape, idle_s: float = 30.0, linger_s: float = 600.0) -> None:
        import socket

        import psutil
        import ray

        context = ray.get_runtime_context()
        self.node = f"{socket.gethostname()}/{context.get_node_id()[:12]}"
        self.shape = shape_of(*shape)
        self.idle_s, self.linger_s = idle_s, linger_s
        self.gpus = float(context.get_assigned_resources().get("GPU", 0.0))
        if not self.gpus:  # before torch meets CUDA in this process
            set_environment({"CUDA_VISIBLE_DEVICES": ""})
        # the process Ray started for this runner once it could place it: its first trial's start
        self._created = psutil.Process().create_time()
        self._lock = threading.Lock()
        self._trials: dict[str, TrialRunner] = {}  # what it runs or holds the end of, by name
        self._ended: dict[str, float] = {}  # when each trial was seen ended (time.monotonic())
        self._current: str | None = None
        self._served = 0
        self._exiting = False
        self._last_call = self._idle_since = time.monotonic()
        threading.Thread(target=self._watch, name="runner-watch", daemon=True).start()

    # -- the backend's verbs (each under the lock, so none sees the runner half-way) --------------
    @contextlib.contextmanager
    def _called(self) -> Iterator[None]:
        """A verb's critical section: the lock, and the controller's call on record."""
        with self._lock:
            self._last_call = time.monotonic()
            yield

    def describe(self) -> dict[str, Any]:
        with self._called():
            return {"node": self.node, "shape": list(self.shape), "pid": os.getpid(),
                    "busy": self._busy(), "current": self._current, "trials": sorted(self._trials),
                    "served": self._served}

    def start(self, name: str, spec: TrialSpec) -> bool:
        """Run `spec` as trial `name`: False, and nothing started, while another trial runs or
        once this runner is exiting."""
        with self._called():
            if self._busy() or self._exiting:
                return False
            # the first trial counts its start from the process's (when Ray placed it, so Python,
            # the imports and Ray's worker are in it); a later one from now, in a warm process
            started = self._created if self._served == 0 else time.time()
            self._served += 1
            self._current = name
            self._trials[name] = TrialRunner(spec, gpus_reserved=self.gpus, started_at=started,
                                             process_trial=self._served)
            return True

    def poll(self, name: str) -> tuple[TrialState | None, str]:
        """Trial `name`'s state (None: this runner does not hold it) and this runner's node."""
        with self._called():
            runner = self._trials.get(name)
        return (runner.poll() if runner is not None else None), self.node

    def cancel(self, name: str) -> None:
        with self._called():
            runner = self._trials.get(name)
        if runner is not None:
            runner.cancel()

    def release(self, name: str) -> None:
        """Forget trial `name`, which has ended (the controller has its final state)."""
        import gc

        with self._called():
            runner = self._trials.get(name)
            if runner is None or not runner.join(0):
                return
            self._forget(name)
        gc.collect()  # the trial's model, optimizer and buffers, before the next one

    # -- internals ---------------------------------------------------------------------------------
    def _busy(self) -> bool:
        runner = self._trials.get(self._current) if self._current else None
        return runner is not None and not runner.join(0)

    def _forget(self, name: str) -> None:
        self._trials.pop(name, None)
        self._ended.pop(name, None)
        if self._current == name:
            self._current = None

    def _watch(self) -> None:
        while True:
            time.sleep(1.0)
            with self._lock:
                now = time.monotonic()
                for name, runner in list(self._trials.items()):
                    if runner.join(0):
                        if name not in self._ended:
                            self._ended[name] = self._idle_since = now
                        if now - self._ended[name] > self.linger_s:  # nobody came for it
                            self._forget(name)
                if self._busy():
                    continue
                if (not self._trials and now - self._idle_since > self.idle_s) \
                        or now - self._last_call > self.linger_s:
                    # under the lock: a `start` comes before this or is refused from here on
                    # (the backend then gives its trial to another runner)
                    self._exiting = True
                    break
        self._exit()

    @staticmethod
    def _exit() -> None:
        """End this runner as Ray's own kill does: Ray then counts the exit as intended (an
        `os._exit` is reported to every driver as a worker that died of a system error)."""
        try:
            import ray

            ray.kill(ray.get_runtime_context().current_actor, no_restart=True)
            time.sleep(10.0)  # the kill is asynchronous; a process still here then goes anyway
        except Exception:  # noqa: BLE001 - no Ray to ask (its node is going): leave directly
            log.debug("a runner's self-kill failed", exc_info=True)
        os._exit(0)


@dataclass
class TrialHandle:
    """One trial as the controller holds it: waiting for a runner, or on one."""

    name: str
    shape: Shape = (1, 0.0, None)
    spec: TrialSpec | None = None  # until a runner has taken it
    seq: int = 0  # submission order
    runner: str | None = None  # the runner's name, once one has it
    actor: Any = None  # that runner's actor handle
    start_ref: Any = None  # the runner's `start`, until it has answered
    poll_ref: Any = None  # the poll in flight, if any
    node: str | None = None  # "<hostname>/<ray node id>" of the runner
    poll_sent_at: float | None = None  # time.monotonic() when the poll in flight was sent
    ended: bool = False  # its final state has been seen
    lost: str | None = None  # why it can never start (its runner died starting)

    def poll_waiting_s(self) -> float:
        """How long the poll in flight has been waiting for its answer (0: none in flight)."""
        return 0.0 if self.poll_sent_at is None else time.monotonic() - self.poll_sent_at


@dataclass
class Runner:
    """One runner as the backend knows it."""

    name: str
    actor: Any
    shape: Shape
    ready_ref: Any = None  # its first `describe`, until it answers (Ray has placed it)
    trial: str | None = None  # the trial it runs, or is being handed
    holds: set[str] = field(default_factory=set)  # trials whose state it keeps
    for_trial: str | None = None  # the waiting trial it was started for

    @property
    def ready(self) -> bool:
        return self.ready_ref is None


class RayBackend:
    """Connects to Ray (embedded local cluster or `address`) and runs trials on `RunnerActor`s.
    `owner` names the controller's runners (``<owner>-runner-<id>``): two controllers on one
    cluster never share one."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 namespace: str = NAMESPACE, linger_s: float = 600.0, idle_s: float = 30.0,
                 owner: str = "condt") -> None:
        self.address = address
        self.num_cpus = num_cpus
        self.namespace = namespace
        self.linger_s, self.idle_s = linger_s, idle_s
        self.owner = owner
        self._owns_ray = False
        self._runner_class: Any = None
        self._runners: dict[str, Runner] = {}
        self._waiting: list[TrialHandle] = []
        self._seq = itertools.count()
        self._dispatched_at = 0.0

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

        if ray.is_initialized():
            try:
                self.shutdown_runners()
            except Exception:  # noqa: BLE001 - a Ray going away: its runners go with it or linger out
                log.debug("stopping the idle runners", exc_info=True)
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
        self._owns_ray = False

    @property
    def connected(self) -> bool:
        import ray

        return ray.is_initialized()

    def describe(self) -> dict[str, Any]:
        """For /api/health: where Ray is and what it has; and for the estimate, the runners that
        are up (`warm_runners`: how many of each shape, busy or free; a trial of that shape that
        one of them takes skips the new process's start)."""
        import ray

        if not ray.is_initialized():
            return {"connected": False, "address": self.address or "embedded"}
        return {"connected": True, "address": self.address or "embedded",
                "resources": {k: v for k, v in ray.cluster_resources().items() if "node:" not in k},
                "available": {k: v for k, v in ray.available_resources().items() if "node:" not in k},
                "warm_runners": self.warm_runners()}

    def warm_runners(self) -> list[dict[str, Any]]:
        """How many placed runners of each shape are up: [{"shape": [cpus, gpus, memory], "count": n}]."""
        counts: dict[Shape, int] = {}
        for runner in list(self._runners.values()):
            if runner.ready:
                counts[runner.shape] = counts.get(runner.shape, 0) + 1
        return [{"shape": list(shape), "count": n} for shape, n in sorted(counts.items(), key=str)]

    def cluster_resources(self) -> dict[str, float]:
        import ray

        return dict(ray.cluster_resources())

    # -- trials ------------------------------------------------------------------------------------
    def submit(self, name: str, spec: TrialSpec, num_cpus: int = 1, num_gpus: float = 0,
               memory: int | None = None) -> TrialHandle:
        """Queue trial `name` for a runner that reserves `num_cpus`, `num_gpus` (a fraction shares
        a GPU) and `memory` bytes (None: no reservation); a runner is started for it if none of
        its shape is free or starting."""
        handle = TrialHandle(name, shape_of(num_cpus, num_gpus, memory), spec, next(self._seq))
        self._waiting.append(handle)
        self._dispatch()
        return handle

    def attach(self, name: str) -> TrialHandle | None:
        """Trial `name` on one of this controller's runners (found by asking them, after a
        restart), with a fresh actor handle; None when no live runner holds it."""
        waiting = next((h for h in self._waiting if h.name == name), None)
        if waiting is not None:
            return waiting
        runner = self._holder(name)
        if runner is None and self._discover():
            runner = self._holder(name)
        if runner is None:
            return None
        actor = self._fresh_actor(runner.name)
        if actor is None:
            self._runners.pop(runner.name, None)
            return None
        runner.actor = actor
        return TrialHandle(name, runner.shape, seq=next(self._seq), runner=runner.name, actor=actor,
                           ended=runner.trial != name)

    def live_names(self) -> set[str]:
        """The trials this controller's live runners hold (running, or ended and not released)."""
        self._discover()
        return {name for r in self._runners.values() for name in r.holds}

    def poll(self, handle: TrialHandle) -> TrialState | None:
        """The trial's state if a poll has come back since the last call, else None (it is still
        waiting for a runner, or busy). Raises `WorkerLost` when its runner died."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError

        if handle.runner is None:
            if handle.lost:
                raise WorkerLost(handle.lost)
            self._dispatch(soon=True)
            if handle.runner is None:
                return None
        if handle.start_ref is not None and not self._started(handle):
            return None
        if handle.poll_ref is None:
            handle.poll_ref = handle.actor.poll.remote(handle.name)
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
            self._runners.pop(handle.runner, None)
            raise WorkerLost(_first_line(exc)) from exc
        if state is None:  # its runner forgot it (nobody polled it for `linger_s`)
            raise WorkerLost(f"the runner {handle.runner} no longer holds the trial")
        if state.done and not handle.ended:
            handle.ended = True
            runner = self._runners.get(handle.runner)
            if runner is not None and runner.trial == handle.name:
                runner.trial = None  # free for the next trial of its shape
                self._dispatch()
        return state

    def cancel(self, handle: TrialHandle) -> None:
        """Cooperative stop: the trial checkpoints at its next check and ends `cancelled`."""
        if handle.actor is not None:
            handle.actor.cancel.remote(handle.name)

    def kill(self, handle: TrialHandle) -> None:
        """The controller is done with the trial: one still waiting leaves the queue, one that has
        ended is released (its runner goes on), one that still runs loses its runner's process."""
        if handle.runner is None:
            self._waiting = [h for h in self._waiting if h is not handle]
            return
        runner = self._runners.get(handle.runner)
        if handle.ended:
            if runner is not None:
                runner.holds.discard(handle.name)
            try:
                handle.actor.release.remote(handle.name)
            except Exception as exc:  # its runner is gone: nothing to release
                log.debug("release %s: %s", handle.name, exc)
            return
        self._runners.pop(handle.runner, None)
        _kill(handle.actor, f"{handle.name} (runner {handle.runner})")

    def kill_named(self, name: str) -> None:
        handle = self.attach(name)
        if handle is not None:
            self.kill(handle)

    def shutdown_runners(self) -> None:
        """Stop the runners that run nothing (a controller's clean stop: their reservations go
        back to the cluster now); those with a trial running keep it, for the next controller."""
        for runner in list(self._runners.values()):
            if runner.trial is None:
                self._runners.pop(runner.name, None)
                self._kill_runner(runner)
        self._waiting.clear()

    # -- the pool ----------------------------------------------------------------------------------
    def _dispatch(self, soon: bool = False) -> None:
        """Hand waiting trials to free runners of their shape, oldest first; start a runner for
        each waiting trial no starting runner covers; stop the starting runners nobody needs and
        the free runners an older trial of another shape waits behind. With `soon`, at most every
        `DISPATCH_EVERY_S` (the scheduler polls each waiting trial every tick)."""
        now = time.monotonic()
        if soon and now - self._dispatched_at < DISPATCH_EVERY_S:
            return
        self._dispatched_at = now
        self._placed()
        free = [r for r in self._runners.values() if r.ready and r.trial is None]
        starting: dict[Shape, list[Runner]] = {}
        for r in self._runners.values():
            if not r.ready:
                starting.setdefault(r.shape, []).append(r)
        waiting_shapes: set[Shape] = set()  # shapes with a trial that found no free runner
        for handle in sorted(self._waiting, key=lambda h: h.seq):
            runner = next((r for r in free if r.shape == handle.shape), None)
            if runner is not None and not waiting_shapes - {handle.shape}:
                free.remove(runner)
                self._start(handle, runner)
                continue
            waiting_shapes.add(handle.shape)
            covered = starting.get(handle.shape)
            if covered:
                covered.pop(0)
            else:
                self._new_runner(handle)
        surplus = [r for rs in starting.values() for r in rs]
        behind = [r for r in free if waiting_shapes - {r.shape}]  # an older trial of another shape waits
        for runner in surplus + behind:
            self._runners.pop(runner.name, None)
            self._kill_runner(runner)

    def _placed(self) -> None:
        """Mark the starting runners Ray has placed (their first `describe` answered); one that
        died starting takes the trial it was started for with it, which says why when polled."""
        import ray
        from ray.exceptions import RayActorError

        starting = {r.ready_ref: r for r in self._runners.values() if not r.ready}
        if not starting:
            return
        ready, _ = ray.wait(list(starting), num_returns=len(starting), timeout=0)
        for ref in ready:
            runner = starting[ref]
            try:
                ray.get(ref)
                runner.ready_ref = None
            except RayActorError as exc:
                self._runners.pop(runner.name, None)
                log.warning("runner %s died while starting: %s", runner.name, _first_line(exc))
                waiting = next((h for h in self._waiting if h.name == runner.for_trial), None)
                if waiting is not None:
                    self._waiting.remove(waiting)
                    waiting.lost = f"its Ray worker died while starting ({_first_line(exc)})"

    def _new_runner(self, handle: TrialHandle) -> None:
        import ray

        if self._runner_class is None:
            self._runner_class = ray.remote(RunnerActor)
        num_cpus, num_gpus, memory = handle.shape
        reserve: dict[str, Any] = {"num_cpus": num_cpus, "num_gpus": num_gpus}
        if memory is not None:
            reserve["memory"] = memory
        name = f"{self.owner}-runner-{uuid.uuid4().hex[:10]}"
        actor = self._runner_class.options(
            name=name, namespace=self.namespace, lifetime="detached", max_restarts=0,
            max_concurrency=4, runtime_env={"env_vars": dict(ACTOR_ENV)}, **reserve,
        ).remote(handle.shape, self.idle_s, self.linger_s)
        self._runners[name] = Runner(name, actor, handle.shape, ready_ref=actor.describe.remote(),
                                     for_trial=handle.name)

    def _start(self, handle: TrialHandle, runner: Runner) -> None:
        self._waiting.remove(handle)
        runner.trial = handle.name
        runner.holds.add(handle.name)
        handle.runner, handle.actor = runner.name, runner.actor
        handle.start_ref = runner.actor.start.remote(handle.name, handle.spec)
        log.debug("trial %s handed to runner %s", handle.name, runner.name)

    def _started(self, handle: TrialHandle) -> bool:
        """Whether the runner has taken the trial; a runner that refused it or died first (it
        was exiting, idle) gives the trial back to the queue."""
        import ray
        from ray.exceptions import RayActorError

        ready, _ = ray.wait([handle.start_ref], timeout=0)
        if not ready:
            return False
        try:
            took = bool(ray.get(handle.start_ref))
        except RayActorError:
            took = False
            self._runners.pop(handle.runner or "", None)
        handle.start_ref = None
        if took:
            handle.spec = None
            return True
        # a runner that refused is exiting (idle) or busy after all: no more trials for it
        self._runners.pop(handle.runner or "", None)
        handle.runner = handle.actor = None
        self._waiting.append(handle)
        self._dispatch()
        return False

    def _holder(self, name: str) -> Runner | None:
        return next((r for r in self._runners.values() if name in r.holds), None)

    def _fresh_actor(self, runner_name: str) -> Any:
        import ray

        try:
            return ray.get_actor(runner_name, namespace=self.namespace)
        except ValueError:
            return None

    def _discover(self) -> bool:
        """Ask this controller's runners that the backend does not know yet (a controller that
        restarted) what they hold; True when some were found."""
        import ray

        prefix = f"{self.owner}-runner-"
        unknown = [n for n in ray.util.list_named_actors(all_namespaces=False)
                   if n.startswith(prefix) and n not in self._runners]
        actors = {n: a for n in unknown if (a := self._fresh_actor(n)) is not None}
        refs = {a.describe.remote(): n for n, a in actors.items()}
        if not refs:
            return False
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=DISCOVER_TIMEOUT_S)
        for ref in ready:
            name = refs[ref]
            try:
                facts = ray.get(ref)
            except Exception as exc:  # died meanwhile
                log.debug("runner %s: %s", name, exc)
                continue
            self._runners[name] = Runner(name, actors[name], shape_of(*facts["shape"]),
                                         trial=facts["current"] if facts["busy"] else None,
                                         holds=set(facts["trials"]))
            log.info("found runner %s holding %s", name, ", ".join(facts["trials"]) or "nothing")
        return bool(ready)

    @staticmethod
    def _kill_runner(runner: Runner) -> None:
        _kill(runner.actor, f"runner {runner.name}")


def _kill(actor: Any, what: str) -> None:
    """Ray's kill of a runner's process (its reservation goes back at once); one already gone is
    fine."""
    import ray

    try:
        ray.kill(actor, no_restart=True)
    except Exception as exc:  # noqa: BLE001 - already gone
        log.debug("kill %s: %s", what, exc)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
