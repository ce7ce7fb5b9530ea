"""This machine's speed for a kind of run, measured with the real trainer: what a cost estimate
needs (the service's `POST /api/sweeps?dry_run=true`).

`measure(config)` loads the run's dataset, builds its `Trainer` and times, on the real code path,
a few pre-training steps, main-phase steps, one evaluation (with the run's number of episodes,
capped at `EVAL_PROBE_STEPS` steps each), one similarity probe and one embedding export. The
result is per unit (seconds per step, per episode step, per probe) so that `predict` can price a
run of any length. Rates depend on the model's shape, the batch sizes, the variant, the domain, the
precision and the threads, not on the run's length or seed: `rate_key` names what they depend on,
and the service keeps one measurement per key and machine in its rate book
(``$CONDT_HOME/step_rates.json`` by default: `service.estimate.rates`).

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
from typing import TYPE_CHECKING, Any

from condt.config import RunConfig

if TYPE_CHECKING:
    from condt.data.catalog import DatasetSpec

EVAL_PROBE_STEPS = 60  # steps per episode of the timed evaluation
TIMED_STEPS = 12  # at most this many timed train steps per phase, after WARMUP_STEPS untimed ones
MIN_TIMED_STEPS = 2  # at least this many, however long they take
PHASE_BUDGET_S = 2.0  # a phase stops being timed after this many seconds (once MIN_TIMED_STEPS ran)
WARMUP_STEPS = 1
# the first kind a process times also warms up what every later kind reuses (the allocator, the
# kernels' code, the environment's): more untimed steps and an untimed evaluation episode
FIRST_WARMUP_STEPS = 4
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
    """A small dataset of the dataset's own shapes, for timing a kind of run without loading (or
    having) its data: the step costs depend on the shapes only. Gym and Adroit: random-action
    episodes in the dataset's environment; Atari: `synthetic_atari_dataset`."""
    import numpy as np

    from condt.data.catalog import get_spec
    from condt.data.trajectories import OfflineDataset
    from condt.envs import make_env

    spec = get_spec(name)
    if spec.domain == "atari":
        return synthetic_atari_dataset(name, seed=seed)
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


def synthetic_atari_dataset(name: str, episodes: int = 6, length: int = 400, seed: int = 0):
    """An Atari dataset of the real format (single 84x84 uint8 frames stacked 4 at sample time,
    the game's actions, sparse rewards), with random frames: what timing an Atari run needs when
    the game's DQN-replay data are not on this machine."""
    import numpy as np

    from condt.data.catalog import get_spec
    from condt.data.generators.atari import NUM_ACTIONS
    from condt.data.trajectories import OfflineDataset

    spec = get_spec(name)
    if spec.domain != "atari" or name not in NUM_ACTIONS:
        raise ValueError(f"{name} is not an Atari game; known: {', '.join(NUM_ACTIONS)}")
    rng = np.random.default_rng(seed)
    n = episodes * length
    lengths = np.full(episodes, length, dtype=np.int64)
    return OfflineDataset(
        name=name, env_id=spec.env_id, observations=rng.integers(0, 256, (n, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, NUM_ACTIONS[name], n).astype(np.int64),
        rewards=(rng.random(n) < 0.05).astype(np.float32),  # returns-to-go over 0-20: many buckets
        episode_starts=np.arange(episodes, dtype=np.int64) * length, episode_lengths=lengths,
        source="stand-in:synthetic-frames", frame_stack=4,
        metadata={"num_actions": NUM_ACTIONS[name]})


# The shapes of each environment's states and actions (what `stand_in_dataset` builds, and what
# the cost model needs without building it): (state shape, action dim or number of actions).
_SHAPES = {"hopper": ((11,), 3), "halfcheetah": ((17,), 6), "walker2d": ((17,), 6),
           "pen": ((45,), 24), "hammer": ((46,), 26), "relocate": ((39,), 30)}


def _spec(dataset: str, spec: DatasetSpec | None) -> DatasetSpec:
    """`spec` where the caller has looked it up already, else the catalog's entry of `dataset`."""
    from condt.data.catalog import get_spec

    return spec if spec is not None else get_spec(dataset)


def kind_shapes(dataset: str, spec: DatasetSpec | None = None) -> tuple[tuple[int, ...], int]:
    """The dataset's state shape and action dimension (number of actions for Atari); `spec`:
    its catalog entry, where the caller has it."""
    from condt.data.generators.atari import NUM_ACTIONS

    spec = _spec(dataset, spec)
    if spec.domain == "atari":
        return (4, 84, 84), NUM_ACTIONS[spec.env_name]
    return _SHAPES[spec.env_name]


# -- the analytic cost model: FLOPs of a step, for pricing a kind before it is measured ---------


def _embed_flops(state_shape: tuple[int, ...], act_dim: int, discrete: bool, h: int,
                 mlp: bool) -> tuple[float, float]:
    """Forward FLOPs of one state's and one action's embedding."""
    if len(state_shape) == 3:  # the Nature CNN (condt.models.embeddings.NatureCNN)
        c, hh, ww = state_shape
        state = 0.0
        for out_c, k, stride in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):
            hh, ww = (hh - k) // stride + 1, (ww - k) // stride + 1
            state += 2.0 * hh * ww * out_c * c * k * k
            c = out_c
        state += 2.0 * c * hh * ww * h
    else:
        state = 2.0 * state_shape[0] * h + (2.0 * h * h if mlp else 0.0)
    action = 0.0 if discrete else 2.0 * act_dim * h + (2.0 * h * h if mlp else 0.0)
    return state, action


def step_flops(cfg: RunConfig, state_shape: tuple[int, ...] | None = None,
               act_dim: int | None = None, spec: DatasetSpec | None = None) -> dict[str, float]:
    """FLOPs of the pieces a rate prices, for a run of `cfg` (resolved): one pre-training step,
    one main-phase step (backward counted as twice the forward), one evaluation step of one
    episode (a forward of its window), one latent (the similarity probe's unit). Matrix products
    only: the embeddings, the GPT's blocks and attention, the head and DTSA's compression. `spec`:
    the dataset's catalog entry, where the caller has it."""
    from condt.config import is_contrastive, uses_product, uses_rotation

    spec = _spec(cfg.dataset, spec)
    if state_shape is None or act_dim is None:
        state_shape, act_dim = kind_shapes(cfg.dataset, spec)
    m, t, c = cfg.model, cfg.train, cfg.contrastive
    h, K, layers = m.embed_dim, m.context_length, m.n_layer
    discrete = spec.discrete
    contrastive = is_contrastive(cfg.variant)
    state, action = _embed_flops(state_shape, act_dim, discrete, h, contrastive and m.embedding == "mlp")
    return_token = not uses_product(cfg.variant) and (
        not uses_rotation(cfg.variant) or bool(m.rotation_keeps_return_token))
    tokens = K * (3 if return_token else 2)
    per_step = state + action + 2.0 * h  # the return's embedding
    window = K * per_step + layers * tokens * (24.0 * h * h + 4.0 * tokens * h) + K * 2.0 * h * act_dim
    latent = state + action + 2.0 * h + (4.0 * h * (m.compress_dim or h) if contrastive else 0.0)
    con = 3.0 * latent * (c.batch_size or 0) * (c.samples_per_class or 2) if contrastive else 0.0
    beta = (t.beta_after_pretrain if t.pretrain_steps else t.beta) or 0.0
    return {"pretrain": con if t.pretrain_steps else 0.0,
            "main": 3.0 * window * t.batch_size + (con / t.contrastive_every if beta > 0 else 0.0),
            "eval": window, "latent": latent}


def rate_group(cfg: RunConfig, threads: int, spec: DatasetSpec | None = None) -> str:
    """The kinds whose rates one another's can be scaled from by FLOPs: same domain, device,
    precision and threads (`spec`: the dataset's catalog entry, where the caller has it)."""
    return f"{_spec(cfg.dataset, spec).domain}|{cfg.device}|{cfg.train.precision}|threads={threads}"


def scaled_rates(source: Rates, source_flops: dict[str, float], flops: dict[str, float]) -> Rates:
    """A kind's provisional rates from a measured kind of its group (`rate_group`): each timed
    piece scaled by the ratio of their FLOPs (`step_flops`); a piece the source does not have
    (a DT's pre-training) at the source's main step's seconds per FLOP. The export (t-SNE of a
    fixed number of points) and the load are the source's."""
    per_flop = source.main_step_s / max(source_flops["main"], 1.0)

    def scale(seconds: float, key: str) -> float:
        if not flops[key]:
            return 0.0
        if seconds > 0 and source_flops[key] > 0:
            return seconds * flops[key] / source_flops[key]
        return per_flop * flops[key]

    return Rates(scale(source.pretrain_step_s, "pretrain"), scale(source.main_step_s, "main"),
                 source.eval_step_s * flops["eval"] / max(source_flops["eval"], 1.0),
                 source.probe_s * flops["latent"] / max(source_flops["latent"], 1.0),
                 source.export_s, source.load_s, source.transitions, source.measured_at, source.machine)


def machine_id() -> str:
    """What the rates are only valid for: host, CPU count and torch build (read from the
    package's metadata, so the service can ask without importing torch)."""
    from importlib import metadata

    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = "none"
    return f"{platform.node()}/{os.cpu_count()}cpu/{platform.machine()}/torch-{torch}"


def rate_key(cfg: RunConfig, threads: int, spec: DatasetSpec | None = None) -> str:
    """Everything a resolved run's speed depends on (not its length, seed or dataset quality);
    `spec`: the dataset's catalog entry, where the caller has it."""
    m, t, c = cfg.model, cfg.train, cfg.contrastive
    main_contrastive = (t.beta_after_pretrain if t.pretrain_steps else t.beta) or 0.0
    return "|".join(str(x) for x in (
        _spec(cfg.dataset, spec).env_name, cfg.variant, cfg.device, t.precision, f"threads={threads}",
        f"d={m.embed_dim}x{m.n_layer}x{m.n_head}", f"K={m.context_length}", f"emb={m.embedding}",
        f"cd={m.compress_dim}", f"B={t.batch_size}", f"BC={c.batch_size}", f"loss={c.loss}",
        f"classes={c.classes}", f"main_con={main_contrastive > 0}/{t.contrastive_every}",
        f"E={cfg.eval.episodes}"))


def _timed(fn, n: int = TIMED_STEPS, budget_s: float = PHASE_BUDGET_S, warmup: int = WARMUP_STEPS) -> float:
    """Mean seconds of `fn` over up to `n` calls (at least MIN_TIMED_STEPS, fewer than `n` once
    `budget_s` is spent), after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    done = 0
    while done < n and (done < MIN_TIMED_STEPS or time.perf_counter() - t0 < budget_s):
        fn()
        done += 1
    return (time.perf_counter() - t0) / done


def measure(cfg: RunConfig, threads: int = 1, dataset=None, load_seconds: float = 0.0,
            export_s: float | None = None, problems: list[str] | None = None,
            first: bool = True) -> Rates:
    """Time the pieces of a run of `cfg` (resolved) on this machine, with `threads` torch threads;
    `dataset` if it is loaded already (it took `load_seconds`). `export_s`: the embedding
    export's seconds timed already for this domain (a t-SNE of a fixed number of points, the same
    for every variant), else timed here. Where the evaluation's environment cannot be made, the
    evaluation is priced from the model's forward alone, and why is appended to `problems`.
    `first`: the process has timed nothing yet (it warms up longer, FIRST_WARMUP_STEPS)."""
    import torch

    from condt.data.registry import load_dataset
    from condt.train import Trainer

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    ds = dataset if dataset is not None else load_dataset(cfg.dataset)
    steps = min(EVAL_PROBE_STEPS, cfg.eval.max_steps or EVAL_PROBE_STEPS, cfg.model.max_ep_len)
    probe_cfg = cfg.with_overrides({"eval.max_steps": steps})
    tr = Trainer(probe_cfg, ds)
    load_s = load_seconds + time.perf_counter() - t0
    pretrain = cfg.train.pretrain_steps
    warmup = FIRST_WARMUP_STEPS if first else WARMUP_STEPS
    pre_s = _timed(tr.step, warmup=warmup) if pretrain else 0.0
    tr.jump_to(pretrain)  # the main phase from here
    main_s = _timed(lambda: (tr.step(), tr.jump_to(pretrain)), warmup=warmup)
    eval_s = 0.0
    if cfg.eval.episodes:
        try:
            if first:  # untimed: one episode of at most 10 steps
                tr.evaluate(episodes=1, max_steps=10)
            res = tr.evaluate()
            eval_s = res.seconds / max(int(res.lengths.sum()), 1)
        except Exception as exc:  # no environment (no ROMs, no MuJoCo): the forward alone
            eval_s = _forward_seconds(tr)
            if problems is not None:
                problems.append(f"{cfg.dataset}'s environment could not be made ({type(exc).__name__}: "
                                f"{exc}): its evaluation is priced from the model's forward alone, "
                                "without the environment's own time")
    t1 = time.perf_counter()
    tr.similarity()
    probe_s = time.perf_counter() - t1
    if not cfg.eval.export_embeddings:
        export_s = 0.0
    elif export_s is None:
        t2 = time.perf_counter()
        tr.embedding_export()
        export_s = time.perf_counter() - t2
    return Rates(pre_s, main_s, eval_s, probe_s, export_s, load_s, ds.num_transitions, time.time(),
                 machine_id())


def _forward_seconds(tr) -> float:
    """Seconds of one window's forward, batched as a main-phase batch (an evaluation step's
    model cost without its environment)."""
    import torch

    b = tr.dt_sampler.sample()
    dev = tr.device
    args = (b.states.to(dev), b.actions.to(dev), b.returns_to_go.to(dev), b.timesteps.to(dev))
    kwargs = {"mask": b.mask.to(dev), "buckets": None if b.buckets is None else b.buckets.to(dev)}
    was = tr.model.training
    tr.model.eval()
    with torch.no_grad():
        seconds = _timed(lambda: tr.model(*args, **kwargs), n=3, budget_s=1.0)
    tr.model.train(was)
    return seconds / len(b.states)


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


def _exit_with_parent(poll_s: float = 1.0) -> None:
    """End this process when the one that started it (the service) has ended: a measurement
    nobody will read must not keep taking the CPU."""
    import threading

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(0)

    threading.Thread(target=watch, daemon=True, name="condt-parent-watch").start()


def main(argv: list[str] | None = None) -> int:
    """Measure each config file given (JSON of a resolved RunConfig), in order, each on a stand-in
    dataset of its shapes (`stand_in_dataset`: the load of the real data is priced per transition,
    `predict`); one JSON line per config: {"key", "group", "flops", "seconds", "rates",
    "problems"} or {"key", "error"}. `seconds`: the measurement's own wall time."""
    import argparse

    from condt.data.catalog import get_spec

    parser = argparse.ArgumentParser(prog="python -m condt.throughput")
    parser.add_argument("configs", nargs="+", metavar="CONFIG.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    _exit_with_parent()
    datasets: dict[str, tuple[Any, float]] = {}
    exports: dict[str, float] = {}  # seconds of the embedding export, per domain
    for path in args.configs:
        with open(path) as f:
            cfg = RunConfig.model_validate(json.load(f))
        key = rate_key(cfg, args.threads)
        t_kind = time.perf_counter()
        try:
            spec = get_spec(cfg.dataset)
            if spec.env_name not in datasets:
                datasets.clear()  # one stand-in in memory at a time
                t0 = time.perf_counter()
                datasets[spec.env_name] = stand_in_dataset(cfg.dataset), time.perf_counter() - t0
            ds, load_seconds = datasets[spec.env_name]
            problems: list[str] = []
            rates = measure(cfg, args.threads, ds, load_seconds, exports.get(spec.domain), problems,
                            first=path == args.configs[0])
            if cfg.eval.export_embeddings:  # a quick probe's has none
                exports.setdefault(spec.domain, rates.export_s)
            print(json.dumps({"key": key, "group": rate_group(cfg, args.threads),
                              "flops": step_flops(cfg, ds.state_shape, ds.act_dim),
                              "seconds": time.perf_counter() - t_kind, "rates": rates.to_json(),
                              "problems": problems}), flush=True)
        except Exception as exc:  # the service shows it; the other configs are still measured
            print(json.dumps({"key": key, "error": f"{type(exc).__name__}: {exc}"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
