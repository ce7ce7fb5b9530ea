"""D4RL-style gym locomotion datasets made here: ARS behaviour policies on gymnasium ``*-v5``.

The D4RL recipe (Fu et al. 2020, §5), with ARS linear policies instead of SAC:

* train one learner; the **expert** is its best policy (highest evaluated return);
* the **medium** policy is a snapshot, taken before the expert, whose return is closest to one
  third of the expert's;
* ``medium`` = rollouts of the medium policy; ``medium-replay`` = every rollout the learner made
  until it reached the medium snapshot (subsampled by whole episodes if larger than asked);
  ``medium-expert`` = medium and expert rollouts, half the transitions each.

Rollouts add Gaussian action noise (``action_noise``, default 0.1; walker2d 0.05) for
diversity, as D4RL's stochastic SAC policies did; evaluations use the same noise. The trained
policies and the learner's history are cached under ``$CONDT_HOME/policies/ars`` keyed by env,
seed and budget, so generating the three qualities of one env trains once.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from condt.data.catalog import DatasetSpec
from condt.data.generators.ars import (
    ARSConfig,
    Episode,
    LinearPolicy,
    RolloutPool,
    cut_episode,
    episodes_arrays,
    pick,
    train,
)
from condt.data.trajectories import OfflineDataset
from condt.paths import condt_home

# ARS hyperparameters. Hopper: the ARS paper's Table 9 (V2-t). HalfCheetah and Walker2d: Table 9
# uses N=32/40 directions, which at our budgets leaves too few iterations (measured: halfcheetah
# 1.3k after 4M steps with N=32 vs 2.9k after 2M with N=8); walker2d with the alive-bonus shift
# collapses to falling at once, so it keeps the bonus (measured in docs/datasets.md).
ARS_DEFAULTS: dict[str, dict[str, Any]] = {
    "hopper": dict(directions=8, top=4, step_size=0.01, noise=0.025, shift=1.0, steps=1_500_000),
    "halfcheetah": dict(directions=8, top=4, step_size=0.02, noise=0.03, shift=0.0, steps=2_000_000),
    "walker2d": dict(directions=8, top=4, step_size=0.02, noise=0.025, shift=0.0, steps=2_000_000),
    # Adroit stand-in learners (generators.adroit): no published ARS settings; chosen here
    "pen": dict(directions=16, top=8, step_size=0.02, noise=0.03, shift=0.0, steps=600_000),
    "hammer": dict(directions=16, top=8, step_size=0.02, noise=0.03, shift=0.0, steps=600_000),
    "relocate": dict(directions=16, top=8, step_size=0.02, noise=0.03, shift=0.0, steps=600_000),
}
# Gaussian action noise of the behaviour (rollouts and evaluations); walker2d's linear policies
# fall over at 0.1 (measured: 1003 -> 606), so it gets less.
ACTION_NOISE = {"hopper": 0.1, "halfcheetah": 0.1, "walker2d": 0.05}
EVAL_EPISODES = 10
MEDIUM_FRACTION = 1.0 / 3.0  # D4RL: medium ~ a third of the expert's return
POLICY_CACHE_VERSION = 1


@dataclass
class BehaviourPolicies:
    """What one ARS run leaves: the expert, the medium snapshot and the learner's history."""

    expert: LinearPolicy
    medium: LinearPolicy
    expert_return: float
    medium_return: float
    info: dict[str, Any]
    history: list[Episode]  # training rollouts up to the medium snapshot


ARS_KNOBS = ("ars_steps", "directions", "top", "step_size", "noise", "shift")


def ars_config(env_name: str, env_id: str, max_episode_steps: int, **budget: Any) -> ARSConfig:
    unknown = sorted(set(budget) - set(ARS_KNOBS))
    if unknown:
        raise TypeError(f"unknown generator setting(s) {unknown} for {env_name}; the ARS budget "
                        f"knobs are {', '.join(ARS_KNOBS)} (plus workers, action_noise, progress)")
    params = {**ARS_DEFAULTS[env_name]}
    if "ars_steps" in budget and budget["ars_steps"] is not None:
        params["steps"] = int(budget["ars_steps"])
    for key in ("directions", "top", "step_size", "noise", "shift"):
        if budget.get(key) is not None:
            params[key] = budget[key]
    return ARSConfig(env_id=env_id, max_episode_steps=max_episode_steps, **params)


def _cache_path(env_name: str, seed: int, key: dict[str, Any]) -> Path:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    d = condt_home() / "policies" / "ars"
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{env_name}-seed{seed}-{digest}.npz"


def _save(path: Path, pol: BehaviourPolicies) -> None:
    obs, act, rew, term, lengths, finals, seeds = (
        episodes_arrays(pol.history) if pol.history else
        (np.zeros((0, pol.expert.weights.shape[1]), np.float32),) * 2 + (np.zeros(0),) * 5)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp.npz")
    np.savez(tmp, **pol.expert.arrays("expert"), **pol.medium.arrays("medium"),
             expert_return=pol.expert_return, medium_return=pol.medium_return,
             info=np.array(json.dumps(pol.info)), h_obs=obs, h_act=act, h_rew=rew, h_term=term,
             h_len=lengths, h_final=finals, h_seed=seeds)
    tmp.rename(path)


def _load(path: Path) -> BehaviourPolicies | None:
    try:
        with np.load(path, allow_pickle=False) as npz:
            z = {k: npz[k] for k in npz.files}  # read each array once
        lengths = z["h_len"].astype(np.int64)
        ends = np.cumsum(lengths)
        starts = ends - lengths
        obs, act, rew, term = z["h_obs"], z["h_act"], z["h_rew"], z["h_term"]
        hist = [Episode(obs[s:e], act[s:e], rew[s:e], bool(term[e - 1]), z["h_final"][i],
                        int(z["h_seed"][i]))
                for i, (s, e) in enumerate(zip(starts, ends, strict=True))]
        return BehaviourPolicies(LinearPolicy.from_arrays(z, "expert"),
                                 LinearPolicy.from_arrays(z, "medium"),
                                 float(z["expert_return"]), float(z["medium_return"]),
                                 json.loads(str(z["info"])), hist)
    except (OSError, KeyError, ValueError):
        return None  # unreadable cache: retrain


def behaviour_policies(spec: DatasetSpec, seed: int, pool: RolloutPool, action_noise: float,
                       progress: bool = True, fraction: float = MEDIUM_FRACTION,
                       from_start: bool = False, **budget: Any) -> BehaviourPolicies:
    """Train (or load from the cache) the expert and medium policies for `spec`'s env.

    The medium snapshot's target return is ``fraction * expert`` (D4RL), or with `from_start`
    ``start + fraction * (expert - start)`` where ``start`` is the untrained policy's return
    (for rewards that can be negative, as in Adroit).
    """
    cfg = ars_config(spec.env_name, spec.env_id, spec.max_ep_len, **budget)
    key = {"v": POLICY_CACHE_VERSION, "ars": cfg.key(), "seed": seed, "action_noise": action_noise,
           "fraction": fraction, "from_start": from_start}
    path = _cache_path(spec.env_name, seed, key)
    if path.exists():
        cached = _load(path)
        if cached is not None:
            cached.info["from_cache"] = str(path)
            return cached
    t0 = time.perf_counter()
    result = train(cfg, pool, seed, record=True, progress=progress)
    snaps = result.snapshots
    expert, expert_ret, expert_checked = pick(snaps, pool, None, EVAL_EPISODES, seed + 10_000,
                                              action_noise)
    start = snaps[0].proxy_return if from_start else 0.0
    target = start + fraction * (expert_ret - start)
    before = [s for s in snaps if s.iteration <= expert.iteration]
    medium, medium_ret, medium_checked = pick(before, pool, target, EVAL_EPISODES, seed + 20_000,
                                              action_noise)
    info = {
        "algorithm": "ARS V2-t, linear policy",
        "ars": cfg.key(),
        "train_steps": result.steps,
        "train_iterations": len(snaps) - 1,
        "train_seconds": round(time.perf_counter() - t0, 1),
        "workers": pool.workers,
        "expert_iteration": expert.iteration,
        "medium_iteration": medium.iteration,
        "medium_target_return": target,
        "medium_fraction_of_expert": medium_ret / expert_ret if expert_ret else None,
        "evaluated_expert_candidates": expert_checked,
        "evaluated_medium_candidates": medium_checked,
        "learning_curve": [[s.steps, round(s.proxy_return, 2)] for s in snaps[:: max(1, len(snaps) // 200)]],
        "eval_episodes": EVAL_EPISODES,
        "action_noise": action_noise,
    }
    pol = BehaviourPolicies(expert.policy, medium.policy, expert_ret, medium_ret, info,
                            result.history[: medium.history_episodes])
    _save(path, pol)
    return pol


def _subsample(history: list[Episode], transitions: int, seed: int) -> list[Episode]:
    """Whole episodes drawn uniformly from the learner's history (kept in learning order) until
    `transitions` steps, the last one cut to fit."""
    total = sum(len(e) for e in history)
    if total <= transitions:
        return list(history)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(history))
    lengths = np.array([len(history[i]) for i in order])
    k = int(np.searchsorted(np.cumsum(lengths), transitions)) + 1
    chosen = sorted(order[:k].tolist())
    out = [history[i] for i in chosen]
    excess = sum(len(e) for e in out) - transitions
    if excess > 0:
        # cut the chronologically last episode
        out[-1] = cut_episode(out[-1], len(out[-1]) - excess)
        if len(out[-1]) == 0:
            out.pop()
    return out


def to_dataset(spec: DatasetSpec, episodes: list[Episode], source: str,
               metadata: dict[str, Any]) -> OfflineDataset:
    obs, act, rew, term, lengths, finals, seeds = episodes_arrays(episodes)
    metadata = {**metadata, "episode_seeds": seeds.tolist(),
                "ref_min_score": spec.ref_min_score, "ref_max_score": spec.ref_max_score,
                "ref_scores_from": "d4rl-infos"}
    return OfflineDataset(
        name=spec.name, env_id=spec.env_id, observations=obs, actions=act, rewards=rew,
        episode_starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]), episode_lengths=lengths,
        source=source, terminals=term, metadata=metadata, final_observations=finals,
    )


def generate_mujoco(spec: DatasetSpec, transitions: int, seed: int, progress: bool = True,
                    workers: int | None = None, action_noise: float | None = None,
                    **budget: Any) -> OfflineDataset:
    """One of hopper/halfcheetah/walker2d × medium/medium-replay/medium-expert."""
    if action_noise is None:
        action_noise = ACTION_NOISE[spec.env_name]
    with RolloutPool(spec.env_id, max_steps=spec.max_ep_len, workers=workers) as pool:
        pol = behaviour_policies(spec, seed, pool, action_noise, progress=progress, **budget)
        data_seed = seed * 7919 + 1
        if spec.quality == "medium":
            episodes = pool.collect(pol.medium, transitions, data_seed, action_noise,
                                    desc="medium rollouts", progress=progress)
        elif spec.quality == "medium-replay":
            episodes = _subsample(pol.history, transitions, data_seed)
        elif spec.quality == "medium-expert":
            half = transitions // 2
            episodes = pool.collect(pol.medium, half, data_seed, action_noise,
                                    desc="medium rollouts", progress=progress)
            episodes += pool.collect(pol.expert, transitions - half, data_seed + 1, action_noise,
                                     desc="expert rollouts", progress=progress)
        else:
            raise ValueError(f"no generator recipe for quality {spec.quality!r}")
    history_steps = sum(len(e) for e in pol.history)
    metadata = {
        "generator": "ars-d4rl-recipe",
        "seed": seed,
        "transitions_requested": transitions,
        "policy_returns": {"expert": pol.expert_return, "medium": pol.medium_return},
        "behaviour": pol.info,
        "history_transitions_until_medium": history_steps,
        "env_kwargs": dict(spec.env_kwargs),
        "description": (f"generated {spec.name}: ARS linear-policy learner on {spec.env_id}, "
                        f"D4RL recipe (expert = best, medium = 1/3 of expert), seed {seed}"),
    }
    return to_dataset(spec, episodes, f"generated:ars-seed{seed}", metadata)
