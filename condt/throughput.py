"""This machine's speed for a kind of run, measured with the real trainer: what a cost estimate
needs (the service's `POST /api/sweeps?dry_run=true`).

`measure(config)` loads the run's dataset, builds its `Trainer` and times, on the real code path,
a few pre-training steps, main-phase steps, one evaluation (with the run's number of episodes,
capped at `EVAL_PROBE_STEPS` steps each), one similarity probe and one embedding export. The
result is per unit (seconds per step, per episode step, per probe) so that `predict` can price a
run of any length. Rates depend on the model's shape, the batch sizes, the variant, the domain, the
precision and the threads, not on the run's length or seed: `rate_key` names what they depend on,
and the service keeps one measurement per key and machine in ``$CONDT_HOME/step_rates.json``.

`python -m condt.throughput CONFIG.json ...` measures each resolved config given and prints one
JSON line per config (the service runs it as a child process, so the measurement's threads and
memory stay out of the API).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

from condt.config import RunConfig

EVAL_PROBE_STEPS = 60  # steps per episode of the timed evaluation
TIMED_STEPS = 12  # timed train steps per phase, after WARMUP_STEPS untimed ones
WARMUP_STEPS = 3
# loading 1M transitions and building the trainer on them (hopper-medium here: 3.5 s + 6.4 s), for
# kinds timed on a stand-in dataset
LOAD_S_PER_MILLION = 10.0


@dataclass(frozen=True)
class Rates:
    """Seconds per unit of work for one kind of run on one machine."""

    pretrain_step_s: float  # one pre-training (contrastive-only) step; 0 where it does not pre-train
    main_step_s: float  # one main-phase step
    eval_step_s: float  # one environment step of one episode inside a batched evaluation
    probe_s: float  # one similarity probe (every train.log_every steps, Fig. 3)
    export_s: float  # the embedding export at the end (t-SNE, Fig. 4)
    load_s: float  # loading the dataset and building the trainer
    transitions: int  # the dataset's size when load_s was measured (a stand-in's: tiny)
    measured_at: float  # unix time
    machine: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Rates:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})


def stand_in_dataset(name: str, episodes: int = 24, max_steps: int = 200, seed: int = 0):
    """A small dataset of random-action episodes in the dataset's own environment, for timing a
    kind of run whose dataset is not on this machine (the step costs depend on its shapes only).
    Not for Atari, whose frames the timing needs from a real dataset."""
    import numpy as np

    from condt.data.catalog import get_spec
    from condt.data.trajectories import OfflineDataset
    from condt.envs import make_env

    spec = get_spec(name)
    if spec.domain == "atari":
        raise ValueError(f"{name}: timing an Atari run needs its dataset (condt data info {name})")
    env = make_env(spec, max_episode_steps=max_steps)
    env.action_space.seed(seed)
    obs, act, rew, lengths = [], [], [], []
    for ep in range(episodes):
        o, _ = env.reset(seed=seed * 1000 + ep)
        n = 0
        while True:
            a = env.action_space.sample()
            obs.append(np.asarray(o, dtype=np.float32))
            act.append(np.asarray(a, dtype=np.float32))
            o, r, term, trunc, _ = env.step(a)
            rew.append(r)
            n += 1
            if term or trunc:
                break
        lengths.append(n)
    env.close()
    lengths_a = np.asarray(lengths)
    return OfflineDataset(name=name, env_id=spec.env_id, observations=np.stack(obs), actions=np.stack(act),
                          rewards=np.asarray(rew, dtype=np.float32),
                          episode_starts=np.concatenate([[0], np.cumsum(lengths_a)[:-1]]),
                          episode_lengths=lengths_a, source="stand-in:random-actions")


def machine_id() -> str:
    """What the rates are only valid for: host, CPU count and torch build (read from the
    package's metadata, so the service can ask without importing torch)."""
    from importlib import metadata

    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = "none"
    return f"{platform.node()}/{os.cpu_count()}cpu/{platform.machine()}/torch-{torch}"


def rate_key(cfg: RunConfig, threads: int) -> str:
    """Everything a resolved run's speed depends on (not its length, seed or dataset quality)."""
    from condt.data.catalog import get_spec

    m, t, c = cfg.model, cfg.train, cfg.contrastive
    main_contrastive = (t.beta_after_pretrain if t.pretrain_steps else t.beta) or 0.0
    return "|".join(str(x) for x in (
        get_spec(cfg.dataset).env_name, cfg.variant, cfg.device, t.precision, f"threads={threads}",
        f"d={m.embed_dim}x{m.n_layer}x{m.n_head}", f"K={m.context_length}", f"emb={m.embedding}",
        f"cd={m.compress_dim}", f"B={t.batch_size}", f"BC={c.batch_size}", f"loss={c.loss}",
        f"classes={c.classes}", f"main_con={main_contrastive > 0}/{t.contrastive_every}",
        f"E={cfg.eval.episodes}"))


def _timed(fn, n: int) -> float:
    for _ in range(WARMUP_STEPS):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def measure(cfg: RunConfig, threads: int = 1, dataset=None, load_seconds: float = 0.0) -> Rates:
    """Time the pieces of a run of `cfg` (resolved) on this machine, with `threads` torch threads;
    `dataset` if it is loaded already (it took `load_seconds`)."""
    import torch

    from condt.data.registry import load_dataset
    from condt.train import Trainer

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    ds = dataset if dataset is not None else load_dataset(cfg.dataset)
    probe_cfg = cfg.with_overrides({"eval.max_steps": min(EVAL_PROBE_STEPS, cfg.model.max_ep_len)})
    tr = Trainer(probe_cfg, ds)
    load_s = load_seconds + time.perf_counter() - t0
    pretrain = cfg.train.pretrain_steps
    pre_s = _timed(tr.step, TIMED_STEPS) if pretrain else 0.0
    tr.step_count = pretrain  # the main phase from here
    main_s = _timed(lambda: (tr.step(), setattr(tr, "step_count", pretrain)), TIMED_STEPS)
    eval_s = 0.0
    if cfg.eval.episodes:
        res = tr.evaluate()
        eval_s = res.seconds / max(int(res.lengths.sum()), 1)
    t1 = time.perf_counter()
    tr.similarity()
    probe_s = time.perf_counter() - t1
    export_s = 0.0
    if cfg.eval.export_embeddings:
        t2 = time.perf_counter()
        tr.embedding_export()
        export_s = time.perf_counter() - t2
    return Rates(pre_s, main_s, eval_s, probe_s, export_s, load_s, ds.num_transitions, time.time(),
                 machine_id())


def eval_episode_steps(cfg: RunConfig, mean_episode_length: float) -> float:
    """Expected steps of one evaluation episode: the data's mean episode length (a policy learned
    from the data tends to live about as long), capped by the evaluation's horizon."""
    cap = cfg.eval.max_steps or cfg.model.max_ep_len
    return float(min(max(mean_episode_length, 1.0), cap))


def predict(cfg: RunConfig, rates: Rates, transitions: int, mean_episode_length: float) -> dict[str, float]:
    """Seconds a run of `cfg` (resolved) takes on the machine of `rates`, by phase."""
    t, e = cfg.train, cfg.eval
    evals = len(cfg.evaluation_steps())
    probe_every = e.similarity_every or t.log_every
    if rates.transitions >= 100_000:  # measured on real data: the load scales with its size
        start = rates.load_s * transitions / rates.transitions
    else:  # measured on a stand-in: its load says nothing of a full dataset's
        start = rates.load_s + LOAD_S_PER_MILLION * transitions / 1e6
    parts = {
        "start": start,
        "pretrain": t.pretrain_steps * rates.pretrain_step_s,
        "main": t.steps * rates.main_step_s,
        "eval": evals * (e.episodes or 0) * eval_episode_steps(cfg, mean_episode_length) * rates.eval_step_s,
        "probes": (t.total_steps // max(probe_every, 1) + 1) * rates.probe_s + rates.export_s,
    }
    parts["total"] = sum(parts.values())
    return parts


def main(argv: list[str] | None = None) -> int:
    """Measure each config file given (JSON of a resolved RunConfig); one JSON line per config:
    {"key": ..., "rates": {...}} or {"key": ..., "error": "..."}."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m condt.throughput")
    parser.add_argument("configs", nargs="+", metavar="CONFIG.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    datasets: dict[str, tuple[Any, float]] = {}
    for path in args.configs:
        with open(path) as f:
            cfg = RunConfig.model_validate(json.load(f))
        key = rate_key(cfg, args.threads)
        try:
            if cfg.dataset not in datasets:
                from condt.data.registry import load_dataset

                datasets.clear()  # one dataset in memory at a time
                from condt.data.registry import DatasetNotAvailable

                t0 = time.perf_counter()
                try:
                    ds = load_dataset(cfg.dataset)
                except DatasetNotAvailable:
                    ds = stand_in_dataset(cfg.dataset)
                datasets[cfg.dataset] = ds, time.perf_counter() - t0
            ds, load_seconds = datasets[cfg.dataset]
            rates = measure(cfg, args.threads, ds, load_seconds)
            print(json.dumps({"key": key, "rates": rates.to_json()}), flush=True)
        except Exception as exc:  # the service shows it; the other configs are still measured
            print(json.dumps({"key": key, "error": f"{type(exc).__name__}: {exc}"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
