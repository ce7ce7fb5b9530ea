"""A loaded offline dataset as flat numpy arrays with episode boundaries.

This is the one in-memory form every source (Minari, D4RL HDF5, DQN-replay, the generators)
produces and every sampler reads. Derived arrays (return-to-go, timesteps, state statistics) are
computed once, vectorised, on construction.

Atari datasets keep single 84x84 uint8 frames (``frame_stack=4``); stacks are built at sample time
by `states(indices)`, so 500k transitions cost ~3.5 GB less than stored stacks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class OfflineDataset:
    name: str
    env_id: str
    observations: np.ndarray  # (N, obs_dim) float32, or (N, 84, 84) uint8 frames when frame_stack > 1
    actions: np.ndarray  # (N, act_dim) float32, or (N,) int64 for discrete actions
    rewards: np.ndarray  # (N,) float32
    episode_starts: np.ndarray  # (E,) int64, index of each episode's first step
    episode_lengths: np.ndarray  # (E,) int64
    source: str = "unknown"  # the `dataset_source` tag, e.g. "generated:ars-seed0"
    terminals: np.ndarray | None = None  # (N,) bool: the episode ended in a terminal state
    metadata: dict[str, Any] = field(default_factory=dict)
    frame_stack: int = 1
    # (E, *obs_shape): the observation after each episode's last step, when the source has it
    # (generators, Minari, D4RL `next_observations`); written to Minari as the (T+1)-th observation.
    final_observations: np.ndarray | None = None

    # derived, filled in __post_init__
    returns_to_go: np.ndarray = field(init=False, repr=False)  # (N,) float32, undiscounted, raw units
    timesteps: np.ndarray = field(init=False, repr=False)  # (N,) int64, step index inside its episode
    episode_index: np.ndarray = field(init=False, repr=False)  # (N,) int64
    episode_returns: np.ndarray = field(init=False, repr=False)  # (E,) float64
    state_mean: np.ndarray = field(init=False, repr=False)
    state_std: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.episode_starts = np.asarray(self.episode_starts, dtype=np.int64)
        self.episode_lengths = np.asarray(self.episode_lengths, dtype=np.int64)
        self.rewards = np.asarray(self.rewards, dtype=np.float32)
        n = len(self.rewards)
        self._validate(n)
        if self.terminals is None:
            self.terminals = np.zeros(n, dtype=bool)
        self.episode_index = np.repeat(np.arange(len(self.episode_starts)), self.episode_lengths)
        self.timesteps = np.arange(n, dtype=np.int64) - self.episode_starts[self.episode_index]
        # return-to-go: reverse cumulative sum inside each episode, in float64 for exactness.
        r = self.rewards.astype(np.float64)
        csum = np.concatenate([[0.0], np.cumsum(r)])
        ends = self.episode_starts + self.episode_lengths
        self.returns_to_go = (csum[ends[self.episode_index]] - csum[:-1]).astype(np.float32)
        self.episode_returns = csum[ends] - csum[self.episode_starts]
        if self.frame_stack == 1:
            obs = self.observations.astype(np.float64)
            self.state_mean = obs.mean(axis=0).astype(np.float32)
            self.state_std = obs.std(axis=0).astype(np.float32)
        else:  # pixels: scaled to [0, 1] at sample time, no per-feature normalisation
            self.state_mean = np.zeros(1, dtype=np.float32)
            self.state_std = np.ones(1, dtype=np.float32)

    def _validate(self, n: int) -> None:
        where = f"dataset '{self.name}' ({self.source})"
        if len(self.observations) != n or len(self.actions) != n:
            raise ValueError(f"{where}: observations ({len(self.observations)}), actions "
                             f"({len(self.actions)}) and rewards ({n}) must have the same length")
        if len(self.episode_starts) != len(self.episode_lengths) or len(self.episode_starts) == 0:
            raise ValueError(f"{where}: needs at least one episode and one length per episode start")
        if (self.episode_lengths <= 0).any():
            raise ValueError(f"{where}: every episode must have at least one step")
        if self.episode_starts[0] != 0 or int(self.episode_lengths.sum()) != n or (
            len(self.episode_starts) > 1
            and not np.array_equal(self.episode_starts[1:], np.cumsum(self.episode_lengths)[:-1])
        ):
            raise ValueError(f"{where}: episodes must be contiguous and cover all {n} steps in order")
        if self.final_observations is not None and (
            len(self.final_observations) != len(self.episode_starts)
            or self.final_observations.shape[1:] != self.observations.shape[1:]
        ):
            raise ValueError(f"{where}: final_observations must hold one observation per episode, "
                             f"shape {(len(self.episode_starts), *self.observations.shape[1:])}, "
                             f"got {self.final_observations.shape}")
        for label, arr in (("observations", self.observations), ("actions", self.actions),
                           ("rewards", self.rewards)):
            if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
                raise ValueError(f"{where}: {label} contain NaN or infinite values")

    # -- shape facts -------------------------------------------------------------------------
    @property
    def num_transitions(self) -> int:
        return len(self.rewards)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts)

    @property
    def discrete(self) -> bool:
        return self.actions.ndim == 1 and np.issubdtype(self.actions.dtype, np.integer)

    @property
    def state_shape(self) -> tuple[int, ...]:
        if self.frame_stack > 1:
            return (self.frame_stack, *self.observations.shape[1:])
        return tuple(self.observations.shape[1:])

    @property
    def act_dim(self) -> int:
        """Continuous: action dimension; discrete: number of actions (max id + 1)."""
        if self.discrete:
            return int(self.metadata.get("num_actions", int(self.actions.max()) + 1))
        return int(self.actions.shape[1])

    # -- sample-time access ------------------------------------------------------------------
    def states(self, indices: np.ndarray, eps: float = 1e-6) -> np.ndarray:
        """Model inputs for flat step `indices` (any shape): normalised float32 vectors, or
        float32 frame stacks in [0, 1] of shape (*indices.shape, frame_stack, 84, 84)."""
        indices = np.asarray(indices, dtype=np.int64)
        if self.frame_stack == 1:
            return ((self.observations[indices] - self.state_mean) / (self.state_std + eps)).astype(
                np.float32
            )
        return self.frames(indices).astype(np.float32) / 255.0

    def frames(self, indices: np.ndarray) -> np.ndarray:
        """uint8 frame stacks (*indices.shape, frame_stack, 84, 84): frames t-k..t of the same
        episode, the first frame repeated before an episode's start. A quarter of the float32
        stacks' memory: the model scales them to [0, 1] in its CNN."""
        indices = np.asarray(indices, dtype=np.int64)
        offsets = np.arange(-(self.frame_stack - 1), 1)
        start = self.episode_starts[self.episode_index[indices]]
        idx = np.maximum(indices[..., None] + offsets, start[..., None])
        return self.observations[idx]

    def summary(self) -> dict[str, Any]:
        ret = self.episode_returns
        return {
            "name": self.name,
            "source": self.source,
            "env_id": self.env_id,
            "episodes": self.num_episodes,
            "transitions": self.num_transitions,
            "return_mean": float(ret.mean()),
            "return_min": float(ret.min()),
            "return_max": float(ret.max()),
            "rtg_min": float(self.returns_to_go.min()),
            "rtg_max": float(self.returns_to_go.max()),
        }
