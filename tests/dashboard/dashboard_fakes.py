"""A stand-in for `service.sweeps` and `service.results` with data shaped exactly as
docs/service-contract.md says, for page-rendering unit tests that need no database, Ray or MLflow.
The tables are made by the real `condt.tables` / `condt.probes` functions from synthetic run records,
as the service makes them."""

from __future__ import annotations

import math

import numpy as np

from condt import mlflow_names as names
from condt import probes, tables
from condt.config import VARIANTS
from condt.data.catalog import DATASETS
from condt.records import Budget, RunRecord

ISO = "2025-12-12T06:00:00"


def _history(n: int, start: float, end: float, noise: float, rng) -> list[dict]:
    steps = np.linspace(0, 500, n)
    return [{"step": int(s), "value": float(start + (end - start) * (1 - math.exp(-s / 150))
                                              + rng.normal(0, noise))} for s in steps]


def _probe(falls: bool, rng) -> dict[str, list[dict]]:
    """The state probe's summary readers with their intervals: both fall for a run that lost the
    state (ConDT here), neither for the others."""
    out = {}
    for (token, reader), start in ((("post", "linear"), 0.62), (("pre", "knn"), 0.8)):
        points = _history(3, start, 0.2 if falls else start + 0.08, 0.01, rng)
        out[names.probe_state(token, reader)] = points
        for stat, shift in (("lo", -0.03), ("hi", 0.03)):
            out[names.probe_state(token, reader, stat)] = [{"step": p["step"], "value": p["value"] + shift}
                                                           for p in points]
    return out


class FakeQueries:
    """Two sweeps: #1 finished (DT and ConDT on hopper-medium, 3 seeds), #2 running."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.submitted: list[dict] = []
        self.runs: dict[int, dict] = {}
        rid = 0
        for sweep_id in (1, 2):  # 1: finished, 2: still running
            for variant in ("dt", "condt"):
                for seed in range(3 if sweep_id == 1 else 1):
                    rid += 1
                    done = sweep_id == 1
                    self.runs[rid] = {
                        "id": rid, "sweep_id": sweep_id, "variant": variant, "dataset": "hopper-medium",
                        "seed": seed,
                        "status": "succeeded" if done else ("running" if variant == "dt" else "failed"),
                        "step": 500 if done else 120, "total_steps": 500, "progress": 1.0 if done else 0.24,
                        "latest_metrics": {"loss/dt": 0.31,
                                           "eval/return_mean": 900.0 + 300 * (variant == "condt") + seed,
                                           "similarity/positive": 0.8, "similarity/negative": 0.2},
                        "mlflow_run_id": f"{rid:032x}", "error": None if done or variant == "dt" else
                        "DatasetNotAvailable: dataset 'hopper-medium' is not available locally",
                        "attempts": 1, "dataset_source": "generated:ars-seed0",
                        "created_at": ISO, "started_at": ISO, "finished_at": ISO if done else None,
                        "eval_history": [800.0 + 100 * seed + 300 * (variant == "condt"), 900.0 + 50 * seed
                                         + 350 * (variant == "condt")] if done else [],
                        "time/total_seconds": 60.0 * (1.3 if variant == "condt" else 1.0) + seed,
                        "budget": {"fidelity": "paper", "steps": 500, "pretrain_steps": 0,
                                   "eval_episodes": 5},
                        "eval_steps": [250, 500],
                    }
        self.metrics = {r: {"loss/dt": _history(11, 1.0, 0.2, 0.02, rng),
                            "loss/contrastive": (_history(11, 4.0, 2.5, 0.05, rng)
                                                 if self.runs[r]["variant"] == "condt" else []),
                            "eval/return_mean": _history(3, 300, 1100, 20, rng),
                            "eval/return_std": [{"step": p["step"], "value": 50.0}
                                                for p in _history(3, 0, 0, 0, rng)],
                            "similarity/positive": _history(11, 0.3, 0.9, 0.01, rng),
                            "similarity/negative": _history(11, 0.3, 0.1, 0.01, rng),
                            **_probe(self.runs[r]["variant"] == "condt", rng)} for r in self.runs}
        self.exports = {}
        for r, run in self.runs.items():
            if run["status"] != "succeeded":
                continue
            buckets = np.repeat(np.arange(10), 30)
            spread = 0.4 if run["variant"] == "condt" else 6.0
            centres = rng.normal(0, 5, (10, 2))
            xy = centres[buckets] + rng.normal(0, spread, (300, 2))
            self.exports[r] = {"variant": run["variant"], "buckets": buckets.tolist(), "x": xy[:, 0].tolist(),
                               "y": xy[:, 1].tolist(), "latent_dim": 50,
                               "quality": probes.cluster_quality(xy, buckets)}

    # -- sweeps and runs -------------------------------------------------------------------
    def _sweep_row(self, sweep_id: int) -> dict:
        runs = [r for r in self.runs.values() if r["sweep_id"] == sweep_id]
        counts = {k: sum(r["status"] == k for r in runs)
                  for k in ("queued", "running", "succeeded", "failed", "cancelled")}
        status = ("running" if counts["running"] or counts["queued"]
                  else ("failed" if counts["failed"] else "succeeded"))
        return {"id": sweep_id, "name": f"sweep {sweep_id}", "created_at": ISO, "status": status,
                "fidelity": "paper",
                "variants": sorted({r["variant"] for r in runs}, key=VARIANTS.index),
                "datasets": ["hopper-medium"], "seeds": sorted({r["seed"] for r in runs}), "counts": counts,
                "progress": sum(r["progress"] for r in runs) / len(runs), "n_runs": len(runs)}

    def _run_row(self, r: dict) -> dict:
        return {k: v for k, v in r.items() if k not in ("eval_history", "time/total_seconds", "budget")}

    def list_sweeps(self, session):
        return [self._sweep_row(i) for i in sorted({r["sweep_id"] for r in self.runs.values()}, reverse=True)]

    def get_sweep(self, session, sweep_id):
        if not any(r["sweep_id"] == sweep_id for r in self.runs.values()):
            return None
        return {**self._sweep_row(sweep_id), "runs": [self._run_row(r) for r in self.runs.values()
                                                       if r["sweep_id"] == sweep_id]}

    def get_run(self, session, run_id):
        r = self.runs.get(run_id)
        if r is None:
            return None
        from condt.config import RunConfig
        from condt.presets import resolve

        cfg = resolve(RunConfig(variant=r["variant"], dataset=r["dataset"], seed=r["seed"]))
        return {**self._run_row(r), "config": cfg.model_dump(mode="json"), "mlflow_url": None}

    def metric_history(self, session, run_id, name):
        return self.metrics.get(run_id, {}).get(name, [])

    def run_metrics(self, session, run_id):
        return {k: v for k, v in self.metrics.get(run_id, {}).items() if v}

    def run_embedding_export(self, session, run_id):
        return self.exports.get(run_id)

    def submit_sweep(self, session, payload):
        self.submitted.append(payload)
        return {"id": 99, "runs": []}

    def cancel_sweep(self, session, sweep_id):
        return self._sweep_row(sweep_id)

    def retry_run(self, session, run_id):
        return self._run_row(self.runs[run_id])

    # -- tables and figures ----------------------------------------------------------------
    def _records(self) -> list[RunRecord]:
        """The finished runs as `service.results.run_record` makes them (probe history included)."""
        return [RunRecord(r["dataset"], r["variant"], r["seed"], eval_history=r["eval_history"],
                          eval_steps=r["eval_steps"], budget=Budget(**r["budget"]),
                          total_seconds=r["time/total_seconds"], dataset_source=r["dataset_source"],
                          probe_history={name: [(p["step"], p["value"]) for p in points]
                                         for name, points in self.metrics.get(r["id"], {}).items()
                                         if name in names.PROBE_SUMMARY_METRICS},
                          run_id=r["id"])
                for r in self.runs.values() if r["status"] == "succeeded"]

    def results_table(self, session, table, view="last", score="return", budget="auto", preset="auto"):
        records = self._records()
        rows = tables.aggregate_table(records, table, view, score, tables.parse_selector(budget), preset)
        from condt import paper

        sources: dict[str, list[str]] = {}
        for r in records:
            sources.setdefault(r.dataset, [])
            if r.dataset_source not in sources[r.dataset]:
                sources[r.dataset].append(r.dataset_source)
        return {"table": table, "title": paper.TABLE_TITLES[table], "view": view, "score": score,
                "rows": rows, "budget": budget, "budgets": tables.table_budgets(records, table),
                "verdicts": tables.verdicts(rows) if table != "overhead" else [], "sources": sources,
                "preset": preset, "preset_comparisons": [] if table == "overhead" else
                tables.preset_comparisons(records, table, view, score)}

    def mlflow_problem(self):
        return None

    def learning_curves(self, session, table, score="return", *, sweep_id=None, budget="auto",
                        preset="auto"):
        return tables.learning_curves(self._records(), table, score, tables.parse_selector(budget), preset)

    def probe_curves(self, session, table, *, sweep_id=None, budget="auto", preset="auto"):
        return tables.probe_curves(self._records(), table, tables.parse_selector(budget), preset)

    def similarity_curves(self, session, dataset=None):
        out = []
        for r in self.runs.values():
            if dataset and r["dataset"] != dataset:
                continue
            m = self.metrics[r["id"]]
            out.append({"run_id": r["id"], "variant": r["variant"], "dataset": r["dataset"],
                        "seed": r["seed"], "loss": "sim_rcrl",
                        "positive": m["similarity/positive"], "negative": m["similarity/negative"]})
        return out

    def tsne_exports(self, session, dataset=None):
        return [{"run_id": r, "variant": self.runs[r]["variant"], "dataset": self.runs[r]["dataset"],
                 "seed": self.runs[r]["seed"], **{k: e[k] for k in ("x", "y", "buckets", "quality")}}
                for r, e in self.exports.items() if not dataset or self.runs[r]["dataset"] == dataset]

    def imported_bundles(self, session):
        return []

    def dataset_choices(self):
        return [{"name": n, "domain": s.domain, "available": n == "hopper-medium",
                 "source": "generated:ars-seed0" if n == "hopper-medium" else "",
                 "episodes": 20 if n == "hopper-medium" else 0,
                 "transitions": 20000 if n == "hopper-medium" else 0}
                for n, s in DATASETS.items()]
