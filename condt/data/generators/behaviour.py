"""The gym datasets from stored SAC behaviour policies: D4RL's recipe, no learner at run time.

The policies were trained once (`condt data train-policies ENV`, `generators.sac`) and are
committed in ``condt/data/policies/<env>.npz``; this module only runs them, in numpy, so making
a dataset needs neither Stable-Baselines3 nor a trained learner:

* ``medium`` = rollouts of the **medium** snapshot: among the learner's snapshots whose evaluated
  return is within 10 % of D4RL's ``<env>-medium-v2`` dataset mean (`D4RL_MEDIUM_RETURN`), the
  one whose history until then has the mean episode return nearest D4RL's medium-replay (the
  two datasets come from one choice; `choose_medium`);
* ``medium-replay`` = the learner's experience until that snapshot, rebuilt: a warm-up of
  uniformly random actions (what SAC does before it learns), then for each stretch of the history
  rollouts of the snapshot taken in its middle. The warm-up is D4RL's learner's by default
  (`D4RL_REPLAY_WARMUP`: 1,000 steps) rather than ours (``learning_starts``, rl-zoo's 10,000;
  ``replay_warmup="learner"``): see `REPLAY_WARMUPS`. Its size is the medium snapshot's step less
  the warm-up steps left out;
* ``medium-expert`` = medium rollouts then **expert** rollouts, as D4RL concatenated its medium
  and expert datasets (D4RL's medium-expert sets hold 2M transitions).

Actions are sampled from the policies' own tanh-Gaussian, as D4RL's SAC policies acted; the
noise of an episode comes from its reset seed, so a dataset is the same for the same seed.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from condt.data.catalog import D4RL_MEAN_RETURN, D4RL_TRANSITIONS, DatasetSpec
from condt.data.generators.ars import Episode, RolloutPool
from condt.data.trajectories import OfflineDataset

POLICY_DIR = Path(__file__).resolve().parent.parent / "policies"
POLICY_FORMAT = 1

D4RL_MEDIUM_RETURN = {env: D4RL_MEAN_RETURN[f"{env}-medium"]
                      for env in ("hopper", "halfcheetah", "walker2d")}

# The uniform-random warm-up at the head of medium-replay. D4RL's medium-replay files are rlkit
# SAC replay buffers (D4RL's scripts/generation/mujoco/convert_buffer.py reads rlkit's
# ``itr_N.pkl`` snapshots), and rlkit's SAC starts learning after 1,000 random steps
# (``min_num_steps_before_training=1000`` in its examples/sac.py); our learner took rl-zoo's
# 10,000 (`generators.sac`). A random episode is 20-odd steps with a return near zero, so the
# longer warm-up adds some 400 (walker2d) to 500 (hopper) near-zero episodes to the history's
# mean: docs/datasets.md measures both. "d4rl" keeps D4RL's 1,000, "learner" all of ours.
D4RL_REPLAY_WARMUP = 1_000
REPLAY_WARMUPS = ("d4rl", "learner")


@dataclass
class SACActor:
    """SB3's SAC actor in numpy: ReLU MLP, then a tanh-squashed Gaussian (SB3's clamp of
    log-std to [-20, 2]), rescaled to the action space's bounds."""

    layers: list[tuple[np.ndarray, np.ndarray]]
    mu: tuple[np.ndarray, np.ndarray]
    log_std: tuple[np.ndarray, np.ndarray]
    low: np.ndarray
    high: np.ndarray
    deterministic: bool = False

    @classmethod
    def from_arrays(cls, z: Any, prefix: str, low: np.ndarray, high: np.ndarray) -> SACActor:
        def lin(name: str) -> tuple[np.ndarray, np.ndarray]:
            return (np.asarray(z[f"{prefix}{name}_w"], np.float32),
                    np.asarray(z[f"{prefix}{name}_b"], np.float32))

        n = sum(1 for k in z if re.fullmatch(re.escape(prefix) + r"l\d+_w", k))
        return cls([lin(f"l{i}") for i in range(n)], lin("mu"), lin("log_std"),
                   np.asarray(low, np.float32), np.asarray(high, np.float32))

    def batch(self, k: int, action_noise: float = 0.0) -> SACActor:
        return self  # one actor for every episode; its noise is its own

    def _latent(self, x: np.ndarray) -> np.ndarray:
        for w, b in self.layers:
            x = np.maximum(w @ x + b, 0.0)
        return x

    def act(self, obs: np.ndarray, rows: np.ndarray, rngs: Any) -> np.ndarray:
        # one row at a time (matrix-vector products): a row's bits do not depend on how many
        # episodes share the batch, so a dataset is the same for any number of workers
        h = np.stack([self._latent(o) for o in obs.astype(np.float32)])
        mean = np.stack([self.mu[0] @ x for x in h]) + self.mu[1]
        if self.deterministic:
            u = mean
        else:
            log_std = np.clip(np.stack([self.log_std[0] @ x for x in h]) + self.log_std[1],
                              -20.0, 2.0)
            eps = np.stack([rngs[i].standard_normal(mean.shape[1]) for i in rows])
            u = mean + np.exp(log_std) * eps.astype(np.float32)
        return self.low + 0.5 * (np.tanh(u) + 1.0) * (self.high - self.low)


@dataclass
class UniformActions:
    """SAC's warm-up before it learns: actions uniform over the action space."""

    low: np.ndarray
    high: np.ndarray

    def batch(self, k: int, action_noise: float = 0.0) -> UniformActions:
        return self

    def act(self, obs: np.ndarray, rows: np.ndarray, rngs: Any) -> np.ndarray:
        return np.stack([rngs[i].uniform(self.low, self.high) for i in rows])


@dataclass
class StoredPolicies:
    """One environment's committed policies and what is known of them."""

    env: str
    medium: SACActor
    expert: SACActor
    replay: list[tuple[int, int, SACActor | UniformActions]]  # (from step, to step, policy)
    meta: dict[str, Any]


def policy_path(env: str) -> Path:
    return POLICY_DIR / f"{env}.npz"


def has_policies(env: str) -> bool:
    return policy_path(env).exists()


def replay_warmup_steps(learning_starts: int, replay_warmup: str = "d4rl") -> int:
    """The random warm-up steps at the head of the rebuilt medium-replay, of the learner's
    `learning_starts`."""
    if replay_warmup not in REPLAY_WARMUPS:
        raise ValueError(f"replay_warmup {replay_warmup!r}: choose one of "
                         f"{', '.join(REPLAY_WARMUPS)} (D4RL's learner's 1,000 random steps, or "
                         f"all of ours)")
    ours = int(learning_starts)
    return ours if replay_warmup == "learner" else min(D4RL_REPLAY_WARMUP, ours)


def load_policies(env: str, low: np.ndarray, high: np.ndarray,
                  replay_warmup: str = "d4rl") -> StoredPolicies:
    path = policy_path(env)
    if not path.exists():
        raise FileNotFoundError(
            f"no stored behaviour policies for {env} ({path}); train them with "
            f"`condt data train-policies {env}` (hours on two cores), or use the ARS learner "
            f"(`condt data generate NAME --learner ars`)")
    with np.load(path, allow_pickle=False) as npz:
        z = {k: npz[k] for k in npz.files}
    meta = json.loads(str(z.pop("meta")))
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: policy format {meta.get('format')}, this version reads "
                         f"{POLICY_FORMAT}; re-export with `condt data train-policies {env} "
                         f"--export-only`")
    medium = SACActor.from_arrays(z, "medium_", low, high)
    expert = SACActor.from_arrays(z, "expert_", low, high)
    starts = int(meta["learning_starts"])
    uniform = UniformActions(np.asarray(low, np.float32), np.asarray(high, np.float32))
    replay: list[tuple[int, int, SACActor | UniformActions]] = [
        (starts - replay_warmup_steps(starts, replay_warmup), starts, uniform)]
    for seg in meta["replay_segments"]:
        replay.append((seg["from"], seg["to"],
                       SACActor.from_arrays(z, f"replay{seg['snapshot']}_", low, high)))
    return StoredPolicies(env, medium, expert, replay, meta)


def _fill(pool: RolloutPool, policy: Any, transitions: int, seed: int, desc: str,
          progress: bool) -> list[Episode]:
    return pool.collect(policy, transitions, seed, 0.0, desc=desc, progress=progress)


def replay_episodes(pool: RolloutPool, pol: StoredPolicies, seed: int, progress: bool,
                    limit: int | None = None) -> list[Episode]:
    """The learner's experience until the medium snapshot, one stretch at a time; with `limit`
    each stretch shrinks in proportion (for small test datasets)."""
    total = sum(b - a for a, b, _ in pol.replay)
    episodes: list[Episode] = []
    for i, (a, b, policy) in enumerate(pol.replay):
        n = b - a if limit is None else max(1, round((b - a) * limit / total))
        episodes += _fill(pool, policy, n, seed * 1009 + i, f"replay {a}-{b}", progress)
    return episodes


def generate_sac(spec: DatasetSpec, transitions: int | None, seed: int, progress: bool = True,
                 workers: int | None = None,
                 replay_warmup: str = "d4rl") -> tuple[list[Episode], dict[str, Any]]:
    """Episodes of one gym dataset from the stored policies, and its provenance."""
    import gymnasium as gym

    from condt.envs import register_envs

    register_envs(spec.env_id)
    space = gym.make(spec.env_id).action_space
    pol = load_policies(spec.env_name, space.low, space.high, replay_warmup)
    data_seed = seed * 7919 + 1
    with RolloutPool(spec.env_id, max_steps=spec.max_ep_len, workers=workers) as pool:
        if spec.quality == "medium":
            episodes = _fill(pool, pol.medium, transitions or D4RL_TRANSITIONS[spec.name], data_seed,
                             "medium rollouts", progress)
        elif spec.quality == "medium-replay":
            episodes = replay_episodes(pool, pol, data_seed, progress, limit=transitions)
        elif spec.quality == "medium-expert":
            n = transitions or D4RL_TRANSITIONS[spec.name]
            episodes = _fill(pool, pol.medium, n // 2, data_seed, "medium rollouts", progress)
            episodes += _fill(pool, pol.expert, n - n // 2, data_seed + 1, "expert rollouts",
                              progress)
        else:
            raise ValueError(f"no generator recipe for quality {spec.quality!r}")
    m = pol.meta
    meta = {
        "generator": "sac-d4rl-recipe",
        "seed": seed,
        "transitions_requested": transitions,
        "policy_returns": {"expert": m["expert"]["return"], "medium": m["medium"]["return"]},
        "behaviour": {k: m[k] for k in ("learner", "settings", "train_seed", "sb3_version",
                                        "medium", "expert", "trained_steps", "train_cpu_s")
                      if k in m},
        "policies_file": f"condt/data/policies/{spec.env_name}.npz",
        "d4rl_mean_return": D4RL_MEAN_RETURN.get(spec.name),
        **({"replay_warmup": {"choice": replay_warmup,
                              "steps": pol.replay[0][1] - pol.replay[0][0],
                              "learner_steps": int(m["learning_starts"])}}
           if spec.quality == "medium-replay" else {}),
        "env_kwargs": dict(spec.env_kwargs),
        "description": (f"generated {spec.name}: Stable-Baselines3 SAC behaviour policies on "
                        f"{spec.env_id}, D4RL recipe (medium = the snapshot at D4RL's medium "
                        f"level, expert = the trained policy), seed {seed}"),
    }
    return episodes, meta


def to_generated(spec: DatasetSpec, transitions: int | None, seed: int, progress: bool = True,
                 workers: int | None = None, replay_warmup: str = "d4rl") -> OfflineDataset:
    from condt.data.generators.mujoco import to_dataset

    episodes, meta = generate_sac(spec, transitions, seed, progress, workers, replay_warmup)
    return to_dataset(spec, episodes, f"generated:sac-seed{seed}", meta)


# -- from a training run's work folder to the committed file -------------------------------------
MAX_REPLAY_SEGMENTS = 16  # about 100 kB a segment; 10 for our learners (docs/datasets.md)
CANDIDATES = 8  # snapshots re-evaluated for each choice
# The medium snapshot, early-stopped as D4RL's: of the snapshots before the expert's, the
# candidates nearest D4RL's medium level; among those whose re-evaluated return is within
# MEDIUM_BAND of it, the one whose history until then (the medium-replay, from D4RL's warm-up on)
# has the mean episode return nearest D4RL's medium-replay; where none is in the band, the
# nearest to the medium level.
MEDIUM_BAND = 0.10


def _history_mean(history: list[dict[str, Any]], step: int, since: int = 0) -> float:
    rets = [h["return"] for h in history if since < h["step"] <= step]
    return float(np.mean(rets)) if rets else float("nan")


def choose_medium(checked: list[list[float]], history: list[dict[str, Any]], target: float,
                  replay_target: float, since: int = 0) -> tuple[int, float, bool]:
    """`checked`: [step, re-evaluated return] per candidate; each gets its history's mean episode
    return (episodes ending after `since`: the replay's warm-up left out) appended. Returns the
    chosen step, its return, and whether it was in the band."""
    for c in checked:  # the learner's own mean episode return until then: its replay's
        c.append(round(_history_mean(history, int(c[0]), since), 1))
    band = [c for c in checked if abs(c[1] - target) <= MEDIUM_BAND * target]
    best = (min(band, key=lambda c: abs(c[2] - replay_target)) if band else
            min(checked, key=lambda c: abs(c[1] - target)))
    return int(best[0]), float(best[1]), bool(band)


def _read_log(workdir: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    rows: list[dict[str, Any]] = []
    for line in (workdir / "log.jsonl").read_text().splitlines():
        if not line:
            continue
        row = json.loads(line)
        # a run resumed from its last saved state logs that stretch again: keep the second telling
        while rows and rows[-1]["step"] > row["step"]:
            rows.pop()
        rows.append(row)
    snaps = [r for r in rows if r["kind"] == "snapshot"
             and (workdir / "snapshots" / f"step_{r['step']:07d}.npz").exists()]
    return snaps, [r for r in rows if r["kind"] == "episode"]


def _snapshot(workdir: Path, step: int) -> dict[str, np.ndarray]:
    with np.load(workdir / "snapshots" / f"step_{step:07d}.npz") as z:
        return {k: z[k].astype(np.float16) for k in z.files}  # stored as committed


def _pick(pool: RolloutPool, workdir: Path, steps: list[int], low: np.ndarray, high: np.ndarray,
          episodes: int, seed: int, score: Any) -> tuple[int, float, list[list[float]]]:
    """The step among `steps` whose re-evaluated (stored-precision) return scores best."""
    checked = []
    for step in steps:
        actor = SACActor.from_arrays(_snapshot(workdir, step), "", low, high)
        ret = float(pool.evaluate(actor, episodes, seed + step).mean())
        checked.append([step, round(ret, 1)])
    best = max(checked, key=lambda c: score(c[1]))
    return int(best[0]), float(best[1]), checked


def replay_plan(medium_step: int, learning_starts: int, grid: int) -> list[dict[str, int]]:
    """Stretches of the learner's history after its warm-up, each with the snapshot in its
    middle (snapshots lie on a `grid` of steps); at most `MAX_REPLAY_SEGMENTS`."""
    span = medium_step - learning_starts
    if span <= 0:
        return []
    width = max(grid, -(-span // MAX_REPLAY_SEGMENTS // grid) * grid)
    out, a = [], learning_starts
    while a < medium_step:
        b = min(a + width, medium_step)
        mid = max(grid, ((a + b) // 2) // grid * grid)
        out.append({"from": a, "to": b, "snapshot": min(mid, medium_step)})
        a = b
    return out


def export_policies(env: str, workdir: Path, out: Path | None = None, eval_episodes: int = 20,
                    workers: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Choose medium and expert from a training run, write ``condt/data/policies/<env>.npz``."""
    import gymnasium as gym

    from condt.data.generators.sac import ENV_IDS

    workdir = Path(workdir)
    train_meta = json.loads((workdir / "meta.json").read_text())
    snaps, history = _read_log(workdir)
    if not snaps:
        raise ValueError(f"{workdir}: no snapshots yet; train first")
    env_id = ENV_IDS[env]
    space = gym.make(env_id).action_space
    target = D4RL_MEDIUM_RETURN[env]
    grid = train_meta["plan"]["snapshot_every"]
    learning_starts = train_meta["settings"]["learning_starts"]
    replay_target = D4RL_MEAN_RETURN[f"{env}-medium-replay"]
    warm_from = learning_starts - replay_warmup_steps(learning_starts)
    with RolloutPool(env_id, workers=workers) as pool:
        top = sorted(snaps, key=lambda r: r["eval_return"])[-CANDIDATES:]
        e_step, e_ret, e_checked = _pick(pool, workdir, sorted(r["step"] for r in top),
                                         space.low, space.high, eval_episodes, 30_000,
                                         lambda r: r)
        early = [r for r in snaps if r["step"] < e_step] or snaps
        near = sorted(early, key=lambda r: abs(r["eval_return"] - target))[:CANDIDATES]
        _, _, m_checked = _pick(pool, workdir, sorted(r["step"] for r in near), space.low,
                                space.high, eval_episodes, 20_000, lambda r: -abs(r - target))
        m_step, m_ret, band = choose_medium(m_checked, history, target, replay_target, warm_from)
    plan = replay_plan(m_step, learning_starts, grid)
    arrays: dict[str, np.ndarray] = {}
    for prefix, step in [("medium_", m_step), ("expert_", e_step)] + [
            (f"replay{s['snapshot']}_", s["snapshot"]) for s in plan]:
        arrays.update({prefix + k: v for k, v in _snapshot(workdir, step).items()})
    until = [h for h in history if warm_from < h["step"] <= m_step]
    last = max(r["step"] for r in snaps)
    meta = {
        "format": POLICY_FORMAT, "env": env, "env_id": env_id,
        "learner": train_meta["learner"], "sb3_version": train_meta.get("sb3_version"),
        "settings": train_meta["settings"], "train_seed": train_meta["plan"]["seed"],
        "learning_starts": learning_starts, "trained_steps": last,
        "train_cpu_s": max(r["cpu_s"] for r in snaps),
        "medium": {"step": m_step, "return": m_ret, "target": target,
                   "replay_target": replay_target, "band": MEDIUM_BAND,
                   "candidates": m_checked, "in_band": bool(band),
                   "eval_episodes": eval_episodes},
        "expert": {"step": e_step, "return": e_ret, "candidates": e_checked,
                   "eval_episodes": eval_episodes},
        "replay_segments": plan,
        "learner_history_until_medium": {  # from D4RL's warm-up on, as the medium-replay
            "episodes": len(until), "transitions": m_step - warm_from,
            "mean_return": float(np.mean([h["return"] for h in until])) if until else None},
        "learning_curve": [[r["step"], round(r["eval_return"], 1)] for r in snaps],
        "stored_precision": "float16",
    }
    path = Path(out) if out else policy_path(env)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    tmp.rename(path)
    return meta
