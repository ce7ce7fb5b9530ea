"""MLflow, the core's one room for it: the client, the experiment, and one trial's run as hooks.

One MLflow run per trial: params = the flattened resolved RunConfig; tags variant, dataset, seed,
fidelity, dataset_source, git_sha and MLflow's own ``mlflow.source.git.commit`` (the same commit),
``runtime.*`` (the device it trained on and why, the CPU kernels) and ``condt.run_key`` when a
controller runs the trial;
metrics loss/*, similarity/*, eval/*, time/*, and MLflow's system/* (`condt.system_metrics`);
the dataset as the run's training input (`condt.mlflow_dataset`); artifacts: the run config,
the final checkpoint, the per-episode eval returns and the embedding export; the final policy as
a logged model (`condt.mlflow_model`). The experiment opens in MLflow's model-training view. The
training loop itself knows no MLflow: `MLflowRun.wrap` adds the logging to its `TrainHooks`.

Tracking URI: ``MLFLOW_TRACKING_URI``, default ``sqlite:///$CONDT_HOME/mlflow.db`` with artifacts
under ``$CONDT_HOME/mlartifacts``. With an MLflow server (``http(s)://``) the experiment takes the
server's artifact root, ``mlflow-artifacts:/...`` under ``mlflow server --serve-artifacts`` (its
default): artifacts go through the server, so a trial on any node, whatever its
``$CONDT_HOME``, writes them and any client reads them back. An MLflow server that goes away
does not stop training: a trial keeps its metrics and tags in memory and writes them when the
server answers again (it tries again after 5 s, doubling up to a minute), and at the end it waits up to
``CONDT_MLFLOW_WAIT_S`` (default 600 s) for the server before it gives up; creating or
re-attaching the run at the start waits the same way. Nothing is lost or written
twice. Uses `MlflowClient` with explicit run ids (no global active
run), so several trials can log from one process. `client()` is the one way anything in the
project makes a client (the service's reader included).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from condt import mlflow_names as names
from condt.paths import condt_home
from condt.settings import get_settings, set_environment

log = logging.getLogger(__name__)
EXPERIMENT = "condt"
# which of MLflow 3's experiment views the UI opens: the classic one for training runs (not GenAI)
EXPERIMENT_KIND = "custom_model_development"


def tracking_uri() -> str:
    return get_settings().tracking_uri or f"sqlite:///{condt_home() / 'mlflow.db'}"


def git_sha() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def commit_tags() -> dict[str, str]:
    """The code's commit, as our tag (``git_sha``) and as MLflow's own (``mlflow.source.git.commit``,
    which its UI shows on the run page); MLflow's is left out where the commit is unknown."""
    sha = git_sha()
    return {names.GIT_SHA: sha, **({names.MLFLOW_GIT_COMMIT: sha} if sha != "unknown" else {})}


def mlflow_wait_s() -> float:
    return get_settings().mlflow_wait_s


def client():
    """An `MlflowClient` for `tracking_uri()` (made under the store lock: see `_store_lock`)."""
    set_environment({"MLFLOW_DISABLE_TELEMETRY": "true"}, keep_set=True)
    if is_server(tracking_uri()):
        # fail fast and let the caller decide: MLflow's own retries (7, with growing sleeps)
        # would stall a training step for minutes while a server is down
        set_environment({"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "1", "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
                         "MLFLOW_HTTP_REQUEST_TIMEOUT": "20"}, keep_set=True)
    from mlflow.tracking import MlflowClient

    with _store_lock():  # the client creates (migrates) the SQLite schema on construction
        return MlflowClient(tracking_uri=tracking_uri())


def is_server(uri: str) -> bool:
    """Whether `uri` is an MLflow tracking server (rather than a store this process opens)."""
    return uri.startswith(("http://", "https://"))


@contextlib.contextmanager
def _store_lock():
    """Serialise the first touch of a SQLite store across processes: MLflow creates the schema
    on first use, and two trials starting together on a new store otherwise race (one fails
    with 'duplicate column name'). A lock file beside the store (`filelock`: any OS)."""
    if not tracking_uri().startswith("sqlite:"):
        yield
        return
    from filelock import FileLock

    with FileLock(condt_home() / ".mlflow-store.lock"):
        yield


def experiment_id(client, name: str = EXPERIMENT) -> str:
    with _store_lock():
        return _experiment_id(client, name)


def artifact_location(uri: str) -> str | None:
    """Where a new experiment keeps its artifacts: a server's own root (None: the server
    decides; ``mlflow-artifacts:/`` when it serves artifacts), else ``$CONDT_HOME/mlartifacts``."""
    if is_server(uri):
        return None
    artifacts = condt_home() / "mlartifacts"
    artifacts.mkdir(parents=True, exist_ok=True)
    return artifacts.as_uri()


_warned_locations: set[str] = set()


def _experiment_id(client, name: str) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        if names.EXPERIMENT_KIND not in exp.tags:  # made before the tag was set: set it once
            client.set_experiment_tag(exp.experiment_id, names.EXPERIMENT_KIND, EXPERIMENT_KIND)
        location = exp.artifact_location or ""
        if is_server(tracking_uri()) and location.startswith("file:") and location not in _warned_locations:
            _warned_locations.add(location)
            log.warning("MLflow experiment '%s' at %s keeps its artifacts at %s, a path on the "
                        "machine that made it, not on the server: a node that does not share that "
                        "path cannot write or read them. Rename the experiment in MLflow's UI so "
                        "that the next trial makes a new one through the server (mlflow-artifacts:/)",
                        name, tracking_uri(), location)
        return exp.experiment_id
    try:
        return client.create_experiment(name, artifact_location=artifact_location(tracking_uri()),
                                        tags={names.EXPERIMENT_KIND: EXPERIMENT_KIND})
    except Exception:  # created concurrently by another trial
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def find_run(mlflow, key: str) -> str | None:
    """The id of the MLflow run tagged with trial key `key`, if an earlier attempt made one."""
    exp = mlflow.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        return None
    runs = mlflow.search_runs([exp.experiment_id], filter_string=f"tags.`{names.RUN_KEY}` = '{key}'",
                              max_results=1)
    return runs[0].info.run_id if runs else None


# -- what the controller writes itself (the trial writes the rest, through `MLflowRun`) -----------
def ensure_store() -> str:
    """Create the MLflow store and the experiment once, before any trial starts: a fresh SQLite
    store migrated by two trials at the same moment fails ('duplicate column')."""
    return experiment_id(client())


def mark_killed(run_id: str) -> None:
    """A run whose worker was killed by force: KILLED in MLflow, as the worker would have set."""
    c = client()
    if c.get_run(run_id).info.status == "RUNNING":
        c.set_terminated(run_id, "KILLED")


def tag_stopped(run_id: str, reason: str) -> None:
    """An early-stopped run: why, on its MLflow run. The worker set its status: KILLED, or
    FINISHED when the trial had ended before the stop reached it (the configuration is stopped
    as a whole all the same, so the row stays `stopped`)."""
    client().set_tag(run_id, names.STOPPED_EARLY, reason[:5000])


# a write that failed on this machine's own disk (read-only, full, not allowed): no retry helps
_LOCAL_ERRNOS = {errno.EROFS, errno.ENOSPC, errno.EACCES, errno.EPERM, errno.EDQUOT}


def _local_fault(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in _LOCAL_ERRNOS


def _patiently(fn, what: str, wait_s: float | None = None):
    """`fn()`, tried again (5 s, doubling up to 60 s) until it works or `wait_s` have passed."""
    deadline = time.monotonic() + (mlflow_wait_s() if wait_s is None else wait_s)
    delay = 5.0
    while True:
        try:
            return fn()
        except Exception as exc:
            if _local_fault(exc):  # waiting cannot fix this machine's disk: say what it is at once
                raise RuntimeError(f"{what}: {type(exc).__name__}: {exc} (a local file, not MLflow at "
                                   f"{tracking_uri()}: check the disk and the data home's "
                                   "permissions)") from exc
            if time.monotonic() + delay > deadline:
                raise RuntimeError(f"MLflow at {tracking_uri()} did not answer for "
                                   f"{mlflow_wait_s():.0f} s ({what}): {type(exc).__name__}: "
                                   f"{str(exc)[:300]}") from exc
            log.warning("MLflow at %s unreachable (%s: %s); trying again in %.0f s", tracking_uri(),
                        what, type(exc).__name__, delay)
            time.sleep(delay)
            delay = min(delay * 2, 60.0)


class MLflowRun:
    """One trial's MLflow run. `run_id` re-attaches to an existing run (resume); else `key` finds
    the run an earlier attempt made with that key, so a crash between "run created" and "the
    controller learnt its id" never leaves a second run behind; else a new run is made (tagged
    with `key` and `tags`, e.g. ``mlflow.parentRunId``). On re-attaching, metrics at steps
    already logged are skipped, so a resumed trial never duplicates a point. `dataset` (the
    loaded `OfflineDataset`) is logged as the run's training input, once. System metrics are
    sampled from here until the run ends."""

    def __init__(self, config, dataset_summary: dict[str, Any], experiment: str = EXPERIMENT,
                 run_id: str | None = None, run_name: str | None = None, key: str | None = None,
                 tags: dict[str, str] | None = None, dataset=None) -> None:
        self.client = client()
        self.config = config
        self.dataset = dataset
        self._pending_metrics: list[Any] = []
        self._pending_tags: list[Any] = []
        self._retry_at = 0.0
        self._backoff = 5.0
        self.unreachable_since: float | None = None
        _patiently(lambda: self._open(config, dataset_summary, experiment, run_id, run_name, key, tags),
                   "opening the trial's run")
        from condt import system_metrics

        self._system_metrics = system_metrics.start(self.run_id, tracking_uri())

    def _open(self, config, dataset_summary, experiment, run_id, run_name, key, tags) -> None:
        """Create the run or re-attach to it; safe to repeat after a failure part-way (the key
        finds a run made by an attempt that failed before its params were written)."""
        from mlflow.entities import RunTag

        if run_id is None and key is not None:
            run_id = find_run(self.client, key)
        if run_id is None:
            exp = experiment_id(self.client, experiment)
            all_tags = {names.VARIANT: config.variant, names.DATASET: config.dataset,
                        names.SEED: str(config.seed), names.FIDELITY: config.fidelity,
                        names.DATASET_SOURCE: dataset_summary.get("source", "unknown"),
                        **commit_tags(), names.MLFLOW_RUN_NAME: run_name or
                        f"{config.variant}-{config.dataset}-s{config.seed}", **(tags or {})}
            if key is not None:
                all_tags[names.RUN_KEY] = key
            run = self.client.create_run(exp, tags=all_tags)
            self.run_id = run.info.run_id
            self._log_params(config, dataset_summary)
            self.client.log_batch(self.run_id, tags=[RunTag(names.MLFLOW_SOURCE_TYPE, "LOCAL")])
            self._log_dataset(logged=False)
            self.last_step: dict[str, int] = {}
        else:
            self.run_id = run_id
            with _store_lock():
                self.client.update_run(run_id, status="RUNNING")
            run = self.client.get_run(run_id)
            if not run.data.params:
                self._log_params(config, dataset_summary)
            self._log_dataset(logged=bool(run.inputs and run.inputs.dataset_inputs))
            self.last_step = self._logged_steps()

    def _log_dataset(self, logged: bool) -> None:
        if self.dataset is not None and not logged:
            from condt.mlflow_dataset import log_dataset

            log_dataset(self.client, self.run_id, self.dataset)

    def _log_params(self, config, dataset_summary: dict[str, Any]) -> None:
        from mlflow.entities import Param

        params = [Param(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v))
                  for k, v in config.flat().items()]
        params += [Param(f"data.{k}", str(v)) for k, v in dataset_summary.items()]
        for i in range(0, len(params), 100):
            self.client.log_batch(self.run_id, params=params[i:i + 100])

    def _logged_steps(self) -> dict[str, int]:
        run = self.client.get_run(self.run_id)
        out = {}
        for key in run.data.metrics:
            hist = self.client.get_metric_history(self.run_id, key)
            out[key] = max(m.step for m in hist) if hist else -1
        return out

    def log_metrics(self, step: int, metrics: dict[str, float]) -> None:
        """Queue the points not logged yet and write what is queued (now, or once MLflow is
        reachable again: see `flush`)."""
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [Metric(k, float(v), now, step) for k, v in metrics.items()
                 if step > self.last_step.get(k, -1)]
        for m in batch:
            self.last_step[m.key] = step
        self._pending_metrics.extend(batch)
        self.flush()

    def flush(self, force: bool = False) -> bool:
        """Write the queued points and tags; True when nothing is left queued. While MLflow is
        unreachable this returns at once (the next try is 5 s later, doubling up to 60 s) unless
        `force`."""
        if not self._pending_metrics and not self._pending_tags:
            return True
        if not force and time.monotonic() < self._retry_at:
            return False
        try:
            while self._pending_tags:
                self.client.log_batch(self.run_id, tags=self._pending_tags[:100])
                del self._pending_tags[:100]
            while self._pending_metrics:  # MLflow takes up to 1000 metrics per batch
                self.client.log_batch(self.run_id, metrics=self._pending_metrics[:1000])
                del self._pending_metrics[:1000]
        except Exception as exc:
            if self.unreachable_since is None:
                self.unreachable_since = time.monotonic()
                log.warning("MLflow at %s unreachable (%s: %s): training goes on, its metrics are "
                            "kept until it answers", tracking_uri(), type(exc).__name__, str(exc)[:200])
            self._retry_at = time.monotonic() + self._backoff
            self._backoff = min(self._backoff * 2, 60.0)
            return False
        if self.unreachable_since is not None:
            log.warning("MLflow at %s answers again after %.0f s; the kept metrics are written",
                        tracking_uri(), time.monotonic() - self.unreachable_since)
        self.unreachable_since, self._backoff, self._retry_at = None, 5.0, 0.0
        return True

    def _flush_patiently(self) -> None:
        def write() -> None:
            if not self.flush(force=True):
                raise ConnectionError("the kept metrics could not be written yet")

        _patiently(write, "writing the kept metrics")

    def log_runtime(self, facts: dict[str, Any]) -> None:
        """`Trainer.runtime` as tags ``runtime.*`` (tags, not params: a resumed attempt on
        another machine may differ, e.g. without a compiler for the CPU kernels)."""
        from mlflow.entities import RunTag

        self._pending_tags.extend(RunTag(names.runtime_tag(k), str(v).lower() if isinstance(v, bool)
                                         else str(v)) for k, v in facts.items())
        self.flush()

    def on_eval(self, step: int, result) -> None:
        self.log_metrics(step, result.summary())

    def wrap(self, hooks):
        """`hooks` with this run's logging first in `on_metrics` and `on_eval`."""
        import dataclasses

        def chain(ours, theirs):
            if theirs is None:
                return ours

            def both(*args):
                ours(*args)
                theirs(*args)
            return both

        return dataclasses.replace(hooks, on_metrics=chain(self.log_metrics, hooks.on_metrics),
                                   on_eval=chain(self.on_eval, hooks.on_eval))

    def finish(self, result, trainer=None) -> None:
        """Time metrics, artifacts and (given the `trainer`) the policy as a logged model; marks
        the run FINISHED. Waits for an unreachable MLflow (up to ``CONDT_MLFLOW_WAIT_S``) rather
        than lose what the trial kept."""
        final = result.steps
        self.log_metrics(final, result.time_metrics())
        self._flush_patiently()
        _patiently(lambda: self._write_results(result), "writing the results")
        if trainer is not None:
            self._log_policy(trainer, final)
        self._stop_system_metrics()
        _patiently(lambda: self.client.set_terminated(self.run_id, "FINISHED"), "marking the run finished")

    def _log_policy(self, trainer, step: int) -> None:
        """The policy as the run's logged model; a failure is a tag and a warning, never the
        trial's failure (the checkpoint holds the same weights)."""
        from condt.mlflow_model import log_policy

        try:
            log_policy(self.client, self.run_id, trainer, step, tracking_uri())
        except Exception as exc:
            log.warning("could not log the policy of MLflow run %s as a model (%s: %s)", self.run_id,
                        type(exc).__name__, str(exc)[:300])
            with contextlib.suppress(Exception):
                self.client.set_tag(self.run_id, names.MODEL_ERROR, f"{type(exc).__name__}: {exc}"[:5000])

    def _stop_system_metrics(self, wait: bool = True) -> None:
        if self._system_metrics is not None:
            self._system_metrics.stop(wait)
            self._system_metrics = None

    def _write_results(self, result) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            config = result.config.model_dump(mode="json")
            (d / names.RUN_CONFIG_ARTIFACT).write_text(json.dumps(config, indent=2))
            (d / names.EVAL_RETURNS_ARTIFACT).write_text(json.dumps(result.evals, indent=1))
            if result.embeddings is not None:
                (d / names.EMBEDDINGS_ARTIFACT).write_text(json.dumps(result.embeddings))
            (d / names.SUMMARY_ARTIFACT).write_text(json.dumps(result.summary(), indent=2))
            self.client.log_artifacts(self.run_id, str(d))
        if result.checkpoint and Path(result.checkpoint).exists():
            self.client.log_artifact(self.run_id, str(result.checkpoint), names.CHECKPOINT_ARTIFACTS)

    def cancel(self) -> None:
        """Stopped on request: KILLED in MLflow; a resume re-attaches with `run_id`. At once:
        an unreachable MLflow is not waited for (the kept points are written by the resume)."""
        self._end("KILLED")

    def fail(self, message: str) -> None:
        from mlflow.entities import RunTag

        self._pending_tags.append(RunTag(names.ERROR, message[:5000]))
        self._end("FAILED")

    def _end(self, status: str) -> None:
        self._stop_system_metrics(wait=self.unreachable_since is None)  # at once while unreachable
        try:
            self.flush(force=True)
            self.client.set_terminated(self.run_id, status)
        except Exception as exc:
            log.warning("could not mark MLflow run %s %s (%s: %s)", self.run_id, status,
                        type(exc).__name__, str(exc)[:200])

    @property
    def artifact_uri(self) -> str:
        return self.client.get_run(self.run_id).info.artifact_uri
