"""Atari datasets made here: a behaviour *mixture* with a wide spread of episode returns.

DQN-replay mixes the whole learning history of a DQN, from random play to a good policy, and
ConDT's return buckets need that spread. Without a trained DQN we make the same shape of data:

* a **skilled** policy per game, reading the ALE RAM (positions from the AtariARI annotations,
  Anand et al. 2019) — Breakout: keep the paddle under the ball, fire to serve; Pong: keep the
  paddle level with the ball; Seaquest: patrol near the surface firing, surface for oxygen;
  Qbert (no usable RAM script): a one-jump look-ahead on a cloned emulator state that picks a
  jump that scores and does not lose a life;
* each episode draws an exploration rate ``epsilon`` from a ladder (1.0 … 0.02, uniform over
  episodes) and takes a uniformly random action with probability ``epsilon``, else the skilled
  action — like the epsilon-greedy DQN of the replay logs from its first to its last checkpoint.

Env: ALE v5 base env with ``frameskip=1``, ``repeat_action_probability=0`` and
`AtariPreprocessing` (frame-skip 4 with max-pooling, 84x84 grayscale), i.e. the paper's App. 2
settings; single frames are stored (uint8), stacks of 4 are built at sample time.
Measured returns per game are in docs/datasets.md.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from condt.data.catalog import DatasetSpec
from condt.data.trajectories import OfflineDataset
from condt.envs import make_env

EPSILON_LADDER = (1.0, 0.75, 0.5, 0.3, 0.15, 0.05, 0.02)
NUM_ACTIONS = {"breakout": 4, "pong": 6, "qbert": 6, "seaquest": 18}

# -- skilled policies (RAM indices: AtariARI ram_annotations) ------------------------------------


def _breakout(ram: np.ndarray, t: int, _env: Any) -> int:
    ball_x, ball_y, paddle_x = int(ram[99]), int(ram[101]), int(ram[72])
    if ball_y == 0 or t % 64 == 0:
        return 1  # FIRE: serve (also after a lost life)
    centre = paddle_x + 8
    if centre < ball_x - 2:
        return 2  # RIGHT
    if centre > ball_x + 2:
        return 3  # LEFT
    return 0


def _pong(ram: np.ndarray, t: int, _env: Any) -> int:
    paddle_y, ball_y = int(ram[51]), int(ram[54])
    if ball_y == 0:
        return 0
    if paddle_y < ball_y - 2:
        return 3  # LEFT moves the paddle down
    if paddle_y > ball_y + 2:
        return 2
    return 0


class _Seaquest:
    def __init__(self) -> None:
        self.heading = 11  # RIGHTFIRE

    def __call__(self, ram: np.ndarray, t: int, _env: Any) -> int:
        x, y, oxygen = int(ram[70]), int(ram[97]), int(ram[102])
        if oxygen < 16:
            return 10  # UPFIRE: surface for air
        if x <= 25:
            self.heading = 11
        elif x >= 125:
            self.heading = 12  # LEFTFIRE
        if y < 30:
            return 16 if self.heading == 11 else 17  # dive a little, still firing
        return self.heading


class _Lookahead:
    """Pick the jump that scores most over a short horizon without losing a life (Qbert)."""

    def __init__(self, moves: tuple[int, ...] = (2, 3, 4, 5), horizon_frames: int = 32,
                 every: int = 3, seed: int = 0):
        self.moves, self.horizon, self.every = moves, horizon_frames, every
        self.rng = np.random.default_rng(seed)
        self.last = moves[0]

    def __call__(self, ram: np.ndarray, t: int, env: Any) -> int:
        if t % self.every:
            return 0
        ale = env.unwrapped.ale
        state, lives = ale.cloneState(), ale.lives()
        scores = []
        for a in self.moves:
            reward, alive = 0.0, True
            action = env.unwrapped._action_set[a]
            for f in range(self.horizon):
                reward += ale.act(action if f < 4 else env.unwrapped._action_set[0])
                if ale.lives() < lives or ale.game_over():
                    alive = False
                    break
            ale.restoreState(state)
            scores.append(reward if alive else -1e9)
        scores = np.array(scores) + self.rng.random(len(scores)) * 1e-3  # random tie-break
        self.last = self.moves[int(np.argmax(scores))]
        return self.last


def skilled_policy(game: str, seed: int) -> Callable[[np.ndarray, int, Any], int]:
    if game == "breakout":
        return _breakout
    if game == "pong":
        return _pong
    if game == "seaquest":
        return _Seaquest()
    if game == "qbert":
        return _Lookahead(seed=seed)
    raise ValueError(f"no behaviour policy for Atari game '{game}'")


# -- episodes ------------------------------------------------------------------------------------
@dataclass
class AtariEpisode:
    frames: np.ndarray  # (T, 84, 84) uint8
    actions: np.ndarray  # (T,) int64
    rewards: np.ndarray  # (T,) float32
    terminated: bool
    final_frame: np.ndarray
    epsilon: float
    seed: int


_ENV_CACHE: dict[str, Any] = {}


def run_episode(spec: DatasetSpec, seed: int, epsilon: float, max_steps: int) -> AtariEpisode:
    """One episode of the mixture behaviour, seeded."""
    env = _ENV_CACHE.get(spec.name)
    if env is None:
        env = _ENV_CACHE[spec.name] = make_env(spec)
    rng = np.random.default_rng([seed, 11])
    policy = skilled_policy(spec.name, seed)
    obs, _ = env.reset(seed=seed)
    n_act = int(env.action_space.n)
    frames, actions, rewards = [], [], []
    terminated = False
    ale = env.unwrapped.ale
    for t in range(max_steps):
        if rng.random() < epsilon:
            a = int(rng.integers(n_act))
        else:
            a = policy(ale.getRAM(), t, env)
        frames.append(obs)
        actions.append(a)
        obs, r, terminated, truncated, _ = env.step(a)
        rewards.append(r)
        if terminated or truncated:
            break
    return AtariEpisode(np.asarray(frames, dtype=np.uint8), np.asarray(actions, dtype=np.int64),
                        np.asarray(rewards, dtype=np.float32), bool(terminated),
                        np.asarray(obs, dtype=np.uint8), float(epsilon), int(seed))


def _job(args: tuple[DatasetSpec, int, float, int]) -> AtariEpisode:
    return run_episode(*args)


def generate_atari(spec: DatasetSpec, transitions: int, seed: int, progress: bool = True,
                   workers: int | None = None, epsilons: tuple[float, ...] = EPSILON_LADDER,
                   max_episode_steps: int | None = None) -> OfflineDataset:
    """About `transitions` steps of the mixture (whole episodes; the last one cut to fit)."""
    if spec.name not in NUM_ACTIONS:
        raise ValueError(f"unknown Atari game '{spec.name}'; known: {', '.join(NUM_ACTIONS)}")
    max_steps = int(max_episode_steps or spec.max_ep_len)
    workers = max(1, workers if workers is not None else min(2, os.cpu_count() or 1))
    rng = np.random.default_rng(seed)
    frames = np.empty((transitions, 84, 84), dtype=np.uint8)
    actions = np.empty(transitions, dtype=np.int64)
    rewards = np.empty(transitions, dtype=np.float32)
    lengths, terms, finals, eps_used, seeds = [], [], [], [], []
    total = 0

    counter = iter(range(1 << 62))

    def next_job() -> tuple[DatasetSpec, int, float, int]:
        # drawn in the parent, in order: the data do not depend on the number of workers
        return (spec, seed * 1_000_003 + next(counter), float(rng.choice(epsilons)), max_steps)

    pool = mp.get_context("fork").Pool(workers) if workers > 1 else None
    pending: deque = deque()
    bar = tqdm(total=transitions, desc=f"atari {spec.name}", unit="step", disable=not progress)
    try:
        while total < transitions:
            if pool is None:
                ep = _job(next_job())
            else:
                while len(pending) < 2 * workers:  # a bounded window of episodes in flight
                    pending.append(pool.apply_async(_job, (next_job(),)))
                ep = pending.popleft().get()
            take = min(len(ep.rewards), transitions - total)
            frames[total:total + take] = ep.frames[:take]
            actions[total:total + take] = ep.actions[:take]
            rewards[total:total + take] = ep.rewards[:take]
            cut = take < len(ep.rewards)
            lengths.append(take)
            terms.append(ep.terminated and not cut)
            finals.append(ep.frames[take] if cut else ep.final_frame)
            eps_used.append(ep.epsilon)
            seeds.append(ep.seed)
            total += take
            bar.update(take)
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
    lengths_a = np.array(lengths, dtype=np.int64)
    terminals = np.zeros(transitions, dtype=bool)
    terminals[np.cumsum(lengths_a)[np.array(terms, dtype=bool)] - 1] = True
    starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]])
    ep_returns = np.add.reduceat(rewards.astype(np.float64), starts)
    by_eps = {f"{e:g}": float(ep_returns[np.array(eps_used) == e].mean())
              for e in sorted(set(eps_used))}
    metadata: dict[str, Any] = {
        "generator": "atari-skill-epsilon-mixture",
        "seed": seed,
        "transitions_requested": transitions,
        "num_actions": NUM_ACTIONS[spec.name],
        "episode_seeds": seeds,
        "episode_epsilons": eps_used,
        "policy_returns": {"by_epsilon": by_eps, "mean": float(ep_returns.mean()),
                           "min": float(ep_returns.min()), "max": float(ep_returns.max())},
        "behaviour": {"mixture": f"epsilon ~ U{list(epsilons)} per episode over a scripted "
                                 f"{spec.name} policy (see condt.data.generators.atari)"},
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "ref_scores_from": "dqn-paper random/human",
        "env_kwargs": dict(spec.env_kwargs),
        "preprocessing": "ALE v5 frameskip=1 + AtariPreprocessing(frame_skip=4, 84x84 gray, "
                         "noop_max=0), repeat_action_probability=0",
        "description": f"generated {spec.name}: epsilon-mixture of a scripted policy, seed {seed}",
    }
    return OfflineDataset(
        name=spec.name, env_id=spec.env_id, observations=frames, actions=actions, rewards=rewards,
        episode_starts=starts, episode_lengths=lengths_a, source=f"generated:atari-mixture-seed{seed}",
        terminals=terminals, metadata=metadata, frame_stack=4,
        final_observations=np.stack(finals).astype(np.uint8),
    )
