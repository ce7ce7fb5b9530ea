"""What a trial's MLflow additions cost: the dataset input (its digest included), the policy as a
logged model, and the last system-metrics sample, against one MLflow run's usual end (metrics,
artifacts and checkpoint), in the same process, taking turns, on a fresh SQLite store.

    .venv/bin/python benchmarks/mlflow_trial_cost.py [--reps 5] [--transitions 1000000]

The model is the gym config's (h 128, 3 layers, K 20); the digest is timed on a synthetic
Hopper-shaped dataset of `--transitions` transitions (the full-size datasets' 1M by default).
Prints min / median / max seconds of each part.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--transitions", type=int, default=1_000_000)
    args = ap.parse_args()
    home = tempfile.mkdtemp(prefix="condt-mlflow-cost-")
    os.environ["CONDT_HOME"] = home
    os.environ.pop("MLFLOW_TRACKING_URI", None)

    import numpy as np
    from common import cpu_header, rollout_dataset

    from condt.config import RunConfig
    from condt.data.trajectories import OfflineDataset
    from condt.experiment import resolve_config
    from condt.mlflow_dataset import digest, log_dataset
    from condt.mlflow_model import log_policy
    from condt.system_metrics import Monitor
    from condt.tracking import MLflowRun, client, tracking_uri
    from condt.train import Trainer

    print(cpu_header())
    ds = rollout_dataset(episodes=40)
    cfg = resolve_config(RunConfig(variant="condt", dataset="hopper-medium").with_overrides(
        {"train.steps": 2, "train.pretrain_steps": 0, "eval.episodes": 1, "eval.every": 0,
         "eval.max_steps": 20}), ds)
    trainer = Trainer(cfg, ds)
    result = trainer.run(checkpoint_dir=Path(home) / "ckpt")
    n = args.transitions
    rng = np.random.default_rng(0)
    big = OfflineDataset("hopper-medium", "Hopper-v5", rng.normal(size=(n, 11)).astype(np.float32),
                         rng.uniform(-1, 1, (n, 3)).astype(np.float32), rng.normal(size=n).astype(np.float32),
                         np.arange(0, n, 1000), np.full(n // 1000, 1000))
    c = client()
    names = ("usual end (metrics, artifacts, checkpoint)", "dataset input", f"digest of {n:,} transitions",
             "policy as a logged model", "system metrics: last sample")
    times: dict[str, list[float]] = {k: [] for k in names}
    for _ in range(args.reps):
        run = MLflowRun(cfg, ds.summary())
        run._stop_system_metrics()  # timed on its own below
        parts = [("usual end (metrics, artifacts, checkpoint)", lambda r=run: (
                     r.log_metrics(result.steps, {"time/total_seconds": 1.0}), r._flush_patiently(),
                     r._write_results(result))),
                 ("dataset input", lambda r=run: log_dataset(c, r.run_id, ds)),
                 (f"digest of {n:,} transitions", lambda: digest(big)),
                 ("policy as a logged model", lambda r=run: log_policy(c, r.run_id, trainer, result.steps,
                                                                       tracking_uri())),
                 ("system metrics: last sample", lambda r=run: _last_sample(Monitor, r.run_id))]
        for name, fn in parts:
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
        c.set_terminated(run.run_id, "FINISHED")
    width = max(map(len, times))
    print(f"{'part':<{width}}  min      median   max      (seconds, {args.reps} reps)")
    for name, ts in times.items():
        print(f"{name:<{width}}  {min(ts):<8.3f} {statistics.median(ts):<8.3f} {max(ts):<8.3f}")


def _last_sample(monitor_cls, run_id: str) -> None:
    from condt.tracking import tracking_uri

    m = monitor_cls(run_id, tracking_uri())
    m.start()
    m.stop()


if __name__ == "__main__":
    main()
