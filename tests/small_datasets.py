"""Small real datasets made in seconds, for tests and benchmarks (not for experiments).

Tests import it by name (pytest puts tests/ on the path, as for `service_testing`); the scripts in
benchmarks/ through `benchmarks/common.py`.
"""

from __future__ import annotations

import numpy as np


def rollout_dataset(name: str = "hopper-medium", episodes: int = 30, seed: int = 0,
                    max_steps: int = 200):
    """A small real Hopper-v5 dataset from a family of noisy linear policies of varied quality,
    so returns spread over a range (the return buckets need spread)."""
    import gymnasium as gym

    from condt.data.trajectories import OfflineDataset

    rng = np.random.default_rng(seed)
    env = gym.make("Hopper-v5", max_episode_steps=max_steps)
    obs_l, act_l, rew_l, lengths, terms = [], [], [], [], []
    for ep in range(episodes):
        W = rng.normal(0, 0.3 + 0.7 * ep / episodes, size=(3, 11))
        o, _ = env.reset(seed=seed * 1000 + ep)
        n = 0
        while True:
            a = np.clip(np.tanh(W @ o) + rng.normal(0, 0.1, 3), -1, 1).astype(np.float32)
            obs_l.append(o.astype(np.float32))
            act_l.append(a)
            o, r, term, trunc, _ = env.step(a)
            rew_l.append(r)
            terms.append(term)
            n += 1
            if term or trunc:
                break
        lengths.append(n)
    env.close()
    lengths = np.asarray(lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return OfflineDataset(name=name, env_id="Hopper-v5", observations=np.stack(obs_l),
                          actions=np.stack(act_l), rewards=np.asarray(rew_l, dtype=np.float32),
                          episode_starts=starts, episode_lengths=lengths,
                          terminals=np.asarray(terms), source=f"test:rollouts-seed{seed}")
