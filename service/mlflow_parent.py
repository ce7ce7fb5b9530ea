"""A parent MLflow run per sweep, with every trial of the sweep its child.

MLflow's UI folds child runs under their parent (tag ``mlflow.parentRunId``), so a sweep is one
row that opens into its trials. The scheduler drives this, once per tick (`SweepParents.tick`),
before it submits any run:

* a sweep with work to do and no parent gets one: tags ``condt.role=sweep``,
  ``condt.sweep_key`` (``<controller instance>/<sweep id>``: sweep ids restart in every service
  database, the MLflow store may be shared), its name; then, on the next tick (after its runs
  are submitted, so that they do not wait for it), params: the grid and the config overrides;
  artifacts ``sweep/payload.json`` (the sweep as a ``POST /api/sweeps`` body) and
  ``sweep/estimate.json`` (the dry run's estimate, from the rates measured so far: none is
  started for it, a measurement would compete with the sweep's own trials);
* each trial is created with ``mlflow.parentRunId`` and, in a search, ``condt.config_index``
  (`child_tags`; the tags travel to the Ray worker in the trial's spec); a trial made while the
  parent could not be, or one whose run an earlier attempt made without the tag, is tagged when
  the sweep ends;
* when the sweep ends, its results (``results/sweep.json``: the sweep and every run as the API
  answers them; ``results/runs.csv``: one row per run; ``results/search.json`` for a search: its
  ranked configurations) are logged and the parent ends FINISHED, FAILED or KILLED (cancelled);
  a retried run re-opens it until the sweep ends again.

Restart-safe: the parent is found again by its ``condt.sweep_key`` tag (one search at start), so a
controller restart never makes a second one, and a parent whose artifacts were not written yet
gets them. A sweep that had ended before its first tick here (an older database, or every run
failed at submission for a missing dataset) gets no parent. MLflow being unreachable never stops
the scheduler: the work is tried again 30 s later, and trials submitted meanwhile get their parent
when the sweep ends.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from sqlalchemy import select

from condt import mlflow_names as names
from condt import tracking
from condt.config import flatten
from service.models import ACTIVE_STATUSES, Run, Sweep
from service.plan import fidelities

log = logging.getLogger("condt.service.mlflow_parent")
END_STATUS = {"succeeded": "FINISHED", "failed": "FAILED", "cancelled": "KILLED"}
RETRY_S = 30.0
PARAM_MAX = 6000  # MLflow 3's longest param value
CSV_METRICS = (names.EVAL_RETURN, names.EVAL_NORMALIZED, names.TIME_TOTAL)


class SweepParents:
    """The parent runs of one controller's sweeps (see the module docstring)."""

    def __init__(self, db) -> None:
        self.db = db
        self.parents: dict[int, str] = {}  # sweep id -> its parent run id
        self.open: set[int] = set()  # parents still RUNNING
        self.done: set[int] = set()  # ended, or never to have a parent
        self._pending_artifacts: set[int] = set()  # params and artifacts not written yet
        self._client = None
        self._loaded = False
        self._retry_at = 0.0

    def key(self, sweep_id: int) -> str:
        return f"{self.db.instance_id}/{sweep_id}"

    def child_tags(self, run: Run) -> dict[str, str]:
        """The MLflow tags that make `run`'s trial a child of its sweep's parent run."""
        tags = {}
        if (parent := self.parents.get(run.sweep_id)) is not None:
            tags[names.MLFLOW_PARENT_RUN_ID] = parent
        if run.config_index is not None:
            tags[names.CONFIG_INDEX] = str(run.config_index)
        return tags

    def tick(self, cluster: dict[str, Any] | None = None) -> None:
        """Create, re-open and end parents as the sweeps need; never raises."""
        if time.monotonic() < self._retry_at:
            return
        try:
            self._tick(cluster)
        except Exception as exc:
            self._retry_at = time.monotonic() + RETRY_S
            log.warning("sweep parent runs in MLflow: %s: %s; trying again in %.0f s",
                        type(exc).__name__, str(exc)[:300], RETRY_S)

    # -- internals ---------------------------------------------------------------------------------
    @property
    def client(self):
        if self._client is None:
            self._client = tracking.client()
        return self._client

    def _load(self) -> None:
        """The parents an earlier life of this controller made (by their key tag)."""
        exp = tracking.experiment_id(self.client)
        prefix = f"{self.db.instance_id}/"
        token = None
        while True:
            page = self.client.search_runs([exp], f"tags.`{names.ROLE}` = '{names.ROLE_SWEEP}' and "
                                           f"tags.`{names.SWEEP_KEY}` LIKE '{prefix}%'",
                                           max_results=1000, page_token=token)
            for run in page:
                sweep_id = int(run.data.tags[names.SWEEP_KEY][len(prefix):])
                self.parents[sweep_id] = run.info.run_id
                if run.info.status == "RUNNING":
                    self.open.add(sweep_id)
                    if run.data.tags.get(names.SWEEP_ARTIFACTS) != names.SWEEP_ARTIFACTS_WRITTEN:
                        self._pending_artifacts.add(sweep_id)
                else:
                    self.done.add(sweep_id)
            token = page.token
            if not token:
                break
        self._loaded = True

    def _tick(self, cluster: dict[str, Any] | None) -> None:
        from service.sweeps import get_sweep, is_imported

        if not self._loaded:
            self._load()
        with self.db.session() as s:
            ids = s.scalars(select(Sweep.id).where(~is_imported(Sweep.id))).all()  # imported: ran elsewhere
            active = set(s.scalars(select(Run.sweep_id).where(Run.status.in_(ACTIVE_STATUSES)).distinct()))
            for sweep_id in ids:
                if sweep_id in self.done:
                    if sweep_id in active and sweep_id in self.parents:  # a run was retried
                        self.client.update_run(self.parents[sweep_id], status="RUNNING")
                        self.done.discard(sweep_id)
                        self.open.add(sweep_id)
                    continue
                if sweep_id in active and sweep_id in self.open and sweep_id not in self._pending_artifacts:
                    continue  # the usual case: a running sweep with its parent
                sweep = s.get(Sweep, sweep_id)
                detail = None if sweep_id in active else get_sweep(s, sweep_id)
                ended = detail is not None and detail["status"] in END_STATUS
                if sweep_id not in self.parents:
                    if ended:
                        self.done.add(sweep_id)
                        continue
                    self._create(s, sweep, cluster)
                elif sweep_id in self._pending_artifacts:
                    self._write_start(s, sweep, self.parents[sweep_id], cluster)
                if ended:
                    self._end(s, sweep, detail)

    def _create(self, session, sweep: Sweep, cluster: dict[str, Any] | None) -> None:
        exp = tracking.experiment_id(self.client)
        tags = {names.ROLE: names.ROLE_SWEEP, names.SWEEP_KEY: self.key(sweep.id),
                names.SWEEP_NAME: sweep.name, names.MLFLOW_RUN_NAME: f"sweep {sweep.id}: {sweep.name}"[:250],
                **tracking.commit_tags(), names.MLFLOW_SOURCE_TYPE: "LOCAL"}
        if sweep.search:
            tags[names.SEARCH_ALGORITHM] = str(sweep.search.get("algorithm"))
        run_id = self.client.create_run(exp, tags=tags).info.run_id
        self.parents[sweep.id] = run_id
        self.open.add(sweep.id)
        log.info("sweep %s: MLflow parent run %s", sweep.id, run_id)
        # its params and artifacts on the next tick, after the sweep's runs are submitted: the
        # estimate and the uploads take seconds (2 s here) that its first trials need not wait for
        self._pending_artifacts.add(sweep.id)

    def _write_start(self, session, sweep: Sweep, run_id: str, cluster: dict[str, Any] | None) -> None:
        from mlflow.entities import Param

        body = payload(sweep)
        params = {"variants": body["variants"], "datasets": body["datasets"], "seeds": body["seeds"],
                  "fidelity": body["fidelity"]}
        params |= {f"config.{k}": v for k, v in flatten(sweep.config or {}).items()}
        if sweep.search:
            params["search"] = sweep.search
        existing = self.client.get_run(run_id).data.params
        batch = [Param(k, _text(v)[:PARAM_MAX]) for k, v in params.items() if k not in existing]
        for i in range(0, len(batch), 100):
            self.client.log_batch(run_id, params=batch[i:i + 100])
        _log_json(self.client, run_id, {
            names.SWEEP_PAYLOAD_ARTIFACT: body,
            names.SWEEP_ESTIMATE_ARTIFACT: sweep_estimate(session, body, cluster)})
        self.client.set_tag(run_id, names.SWEEP_ARTIFACTS, names.SWEEP_ARTIFACTS_WRITTEN)
        self._pending_artifacts.discard(sweep.id)

    def _end(self, session, sweep: Sweep, detail: dict[str, Any]) -> None:
        run_id = self.parents[sweep.id]
        files: dict[str, Any] = {names.SWEEP_RESULTS_ARTIFACT: detail,
                                 names.SWEEP_RUNS_ARTIFACT: runs_csv(detail["runs"])}
        if sweep.search:
            from service.search.runs import search_results

            files[names.SEARCH_RESULTS_ARTIFACT] = search_results(session, sweep.id)
        _log_json(self.client, run_id, files)
        self._adopt(detail["runs"], run_id)
        self.client.set_tag(run_id, names.SWEEP_STATUS, detail["status"])
        self.client.set_terminated(run_id, END_STATUS[detail["status"]])
        self.open.discard(sweep.id)
        self.done.add(sweep.id)
        log.info("sweep %s: MLflow parent run %s ended %s", sweep.id, run_id, END_STATUS[detail["status"]])

    def _adopt(self, runs: list[dict[str, Any]], parent_id: str) -> None:
        """Tag as `parent_id`'s children the sweep's trial runs that lack the tag (made while the
        parent could not be): one search per 100 runs, a write only for those missing it."""
        ids = [r["mlflow_run_id"] for r in runs if r.get("mlflow_run_id")]
        exp = tracking.experiment_id(self.client)
        for i in range(0, len(ids), 100):
            quoted = ", ".join(f"'{rid}'" for rid in ids[i:i + 100])
            for run in self.client.search_runs([exp], f"attributes.run_id IN ({quoted})", max_results=100):
                if run.data.tags.get(names.MLFLOW_PARENT_RUN_ID) != parent_id:
                    self.client.set_tag(run.info.run_id, names.MLFLOW_PARENT_RUN_ID, parent_id)
                    log.info("MLflow run %s: made a child of sweep parent %s", run.info.run_id, parent_id)


def payload(sweep: Sweep) -> dict[str, Any]:
    """The stored sweep as the body of ``POST /api/sweeps`` that would submit it again."""
    presets = fidelities(sweep)
    body: dict[str, Any] = {"name": sweep.name, "variants": list(sweep.variants),
                            "datasets": list(sweep.datasets), "seeds": list(sweep.seeds),
                            "fidelity": presets[0] if len(presets) == 1 else presets,
                            "config": sweep.config or {}}
    if sweep.search:
        body["search"] = sweep.search
    if sweep.resources:
        body["resources"] = sweep.resources
    return body


def sweep_estimate(session, body: dict[str, Any], cluster: dict[str, Any] | None) -> dict[str, Any]:
    """The dry run's answer for `body`, from the step rates already measured (none is started:
    it would compete with the sweep's trials). Never raises: a failure is the answer's error."""
    try:
        from service import estimate
        from service.api.schemas.requests import SweepCreate

        return estimate.estimate_sweep(session, SweepCreate.model_validate(body), cluster,
                                       measure=False).model_dump(mode="json")
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def runs_csv(runs: list[dict[str, Any]]) -> str:
    """One row per run: its grid point, status and final numbers."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["run_id", "variant", "dataset", "seed", "config_index", "params", "status", "step",
                "total_steps", *CSV_METRICS, "mlflow_run_id", "error"])
    for r in runs:
        m = r.get("latest_metrics") or {}
        w.writerow([r["id"], r["variant"], r["dataset"], r["seed"], r.get("config_index"),
                    json.dumps(r["params"]) if r.get("params") else "", r["status"], r["step"],
                    r.get("total_steps"), *(m.get(k) for k in CSV_METRICS), r.get("mlflow_run_id"),
                    r.get("error") or ""])
    return out.getvalue()


def _text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _log_json(client, run_id: str, files: dict[str, Any]) -> None:
    """Log `files` (artifact path -> text, or a value written as JSON) as the run's artifacts."""
    from service.jsonsafe import clean

    with tempfile.TemporaryDirectory() as tmp:
        for path, content in files.items():
            text = content if isinstance(content, str) else json.dumps(clean(content), indent=1, default=str)
            (Path(tmp) / path).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / path).write_text(text)
        client.log_artifacts(run_id, tmp)
