"""Vectorised mini-batch samplers: DT windows (DT's `get_batch`) and contrastive batches (Alg. 2).

No per-sample Python loop: every batch is a handful of numpy gathers. Each sampler owns a
`numpy.random.Generator`; its state goes into checkpoints so a resumed run draws the same batches.
A sampler's `sample()` is `batch(*draw())`: the random part, then the gathers. On a GPU the
trainer runs the same samplers on the device instead (`condt.data.device_samplers`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from condt.buckets import assign_buckets, bucket_edges
from condt.data.trajectories import OfflineDataset


@dataclass
class Batch:
    states: torch.Tensor  # (B, K, *S) float32
    actions: torch.Tensor  # (B, K, A) float32 | (B, K) int64
    returns_to_go: torch.Tensor  # (B, K) float32, scaled
    timesteps: torch.Tensor  # (B, K) int64
    mask: torch.Tensor  # (B, K) bool, False = left padding
    buckets: torch.Tensor | None  # (B, K) int64 return buckets (DT+Rot)


@dataclass
class ContrastiveBatch:
    """`m` tuples per class, classes along dim 0: Alg. 2 shapes (B_C, m, *)."""

    states: torch.Tensor  # (B_C, m, *S)
    actions: torch.Tensor  # (B_C, m, A) | (B_C, m)
    returns_to_go: torch.Tensor  # (B_C, m), scaled
    labels: torch.Tensor  # (B_C,) class ids (bucket or window index)


class _StateSource:
    """Model inputs for flat indices. Vector states are normalised once and kept as a torch
    tensor (gathers then cost one index_select); uint8 frame stacks are built per batch."""

    def __init__(self, ds: OfflineDataset, eps: float) -> None:
        self.ds = ds
        self.eps = eps
        self.table = (torch.from_numpy(ds.states(np.arange(ds.num_transitions), eps=eps))
                      if ds.frame_stack == 1 else None)

    def __call__(self, idx: np.ndarray) -> torch.Tensor:
        if self.table is not None:
            flat = torch.from_numpy(idx.reshape(-1))
            return self.table.index_select(0, flat).reshape(*idx.shape, -1)
        return torch.from_numpy(self.ds.frames(idx))  # uint8: the Nature CNN scales them


def _model_states(x: torch.Tensor) -> torch.Tensor:
    """Vector states as float32; frame stacks stay uint8 (4x less memory per batch)."""
    return x if x.dtype == torch.uint8 else x.float()


class _HostDraws:
    """A sampler's numpy generator, whose state goes into checkpoints."""

    rng: np.random.Generator

    def rng_state(self) -> dict[str, Any]:
        return self.rng.bit_generator.state

    def set_rng_state(self, state: Any) -> bool:
        """Restore a state `rng_state` made; False (and nothing changed) for another kind's (a
        device sampler's, `condt.data.device_samplers`)."""
        if not isinstance(state, dict) or "bit_generator" not in state:
            return False
        self.rng.bit_generator.state = state
        return True


def trajectory_weights(ds: OfflineDataset, keep: np.ndarray, scheme: str) -> np.ndarray:
    """Sampling probability per kept episode: by length (original DT and both reference codes),
    uniformly, or by return (what the paper's §5.3 says DT does, docs/fidelity.md item 14; shifted to
    be positive)."""
    if scheme == "length":
        w = ds.episode_lengths[keep].astype(np.float64)
    elif scheme == "uniform":
        w = np.ones(len(keep))
    elif scheme == "return":
        r = ds.episode_returns[keep]
        w = r - r.min() + 1e-6 * max(1.0, abs(r).max())
    else:
        raise ValueError(f"unknown trajectory_sampling '{scheme}' (length, uniform, return)")
    return w / w.sum()


class DTBatchSampler(_HostDraws):
    """(B, K) windows: trajectory by weight, start uniform in [0, T-1], left-padded (as the reference
    code's `get_batch`)."""

    def __init__(self, ds: OfflineDataset, context_length: int, batch_size: int, rtg_scale: float,
                 max_ep_len: int, sampling: str = "length", min_trajectory_length: int = 1,
                 bucket_ids: np.ndarray | None = None, state_eps: float = 1e-6, seed: int = 0,
                 states: _StateSource | None = None) -> None:
        self.ds, self.K, self.B = ds, context_length, batch_size
        self.rtg_scale, self.max_ep_len = rtg_scale, max_ep_len
        self.keep = np.flatnonzero(ds.episode_lengths >= min_trajectory_length)
        if len(self.keep) == 0:
            raise ValueError(f"dataset '{ds.name}' has no trajectory of at least "
                             f"{min_trajectory_length} steps (train.min_trajectory_length)")
        self.p = trajectory_weights(ds, self.keep, sampling)
        self.bucket_ids = bucket_ids
        self.states = states or _StateSource(ds, state_eps)
        self.rng = np.random.default_rng(seed)
        self.discrete = ds.discrete

    def sample(self) -> Batch:
        return self.batch(*self.draw())

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        """The batch's random part: each window's episode (by weight) and its last step's
        offset in it (uniform in [0, T-1])."""
        ep = self.keep[self.rng.choice(len(self.keep), size=self.B, p=self.p)]
        return ep, (self.rng.random(self.B) * self.ds.episode_lengths[ep]).astype(np.int64)

    def batch(self, ep: np.ndarray, si: np.ndarray) -> Batch:
        """The windows of episodes `ep` ending at offsets `si`, left-padded to K steps."""
        ds, K, B = self.ds, self.K, len(ep)
        length = ds.episode_lengths[ep]
        real = np.minimum(K, length - si)  # steps in the window
        k = np.arange(K)
        pad = (K - real)[:, None]
        mask = k[None, :] >= pad
        idx = ds.episode_starts[ep][:, None] + si[:, None] + (k[None, :] - pad)
        idx = np.where(mask, idx, ds.episode_starts[ep][:, None])  # any valid index; masked below
        mask_t = torch.from_numpy(mask)
        states = self.states(idx) * mask_t.reshape(B, K, *([1] * (len(ds.state_shape))))
        acts = torch.from_numpy(ds.actions[idx])
        acts = acts * mask_t if self.discrete else acts * mask_t[..., None]
        rtg = torch.from_numpy(ds.returns_to_go[idx] / np.float32(self.rtg_scale)) * mask_t
        ts = torch.from_numpy(np.minimum(ds.timesteps[idx], self.max_ep_len - 1)) * mask_t
        buckets = (torch.from_numpy(self.bucket_ids[idx]) * mask_t
                   if self.bucket_ids is not None else None)
        return Batch(_model_states(states), acts.long() if self.discrete else acts.float(), rtg.float(),
                     ts.long(), mask_t, buckets)


class ReturnBucketSampler(_HostDraws):
    """Alg. 2 (paper): B_C distinct non-empty buckets, `m` distinct (g, s, a) tuples from each.

    The first tuple of a class is the anchor, the second its positive; the other classes' tuples
    are the negatives. Buckets with fewer than `m` steps are never drawn.
    """

    def __init__(self, ds: OfflineDataset, bucket_ids: np.ndarray, batch_size: int, rtg_scale: float,
                 samples_per_class: int = 2, state_eps: float = 1e-6, seed: int = 0,
                 states: _StateSource | None = None) -> None:
        self.ds, self.m, self.rtg_scale = ds, samples_per_class, rtg_scale
        order = np.argsort(bucket_ids, kind="stable")
        ids, starts, counts = np.unique(bucket_ids[order], return_index=True, return_counts=True)
        ok = counts >= samples_per_class
        if ok.sum() < 2:
            raise ValueError(f"dataset '{ds.name}': fewer than 2 return buckets hold "
                             f"{samples_per_class} steps; lower contrastive.num_buckets")
        self.order, self.bucket, self.start, self.count = order, ids[ok], starts[ok], counts[ok]
        self.B = min(batch_size, len(self.bucket))
        self.states = states or _StateSource(ds, state_eps)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> ContrastiveBatch:
        return self.batch(*self.draw())

    def draw(self) -> tuple[np.ndarray, np.ndarray]:
        """The batch's random part: B_C distinct buckets (positions in `self.bucket`) and `m`
        distinct member positions in each."""
        choice = self.rng.choice(len(self.bucket), size=self.B, replace=False)
        count = self.count[choice][:, None]
        # m distinct positions per bucket, vectorised over buckets: the j-th pick is uniform over
        # the count-j members not yet taken (skip over the earlier picks in ascending order).
        picks = np.empty((self.B, self.m), dtype=np.int64)
        for j in range(self.m):  # j-th pick avoids the earlier ones by skipping over them
            r = (self.rng.random(self.B) * (count[:, 0] - j)).astype(np.int64)
            prev = np.sort(picks[:, :j], axis=1)
            for q in range(j):
                r += (r >= prev[:, q]).astype(np.int64)
            picks[:, j] = r
        return choice, picks

    def batch(self, choice: np.ndarray, picks: np.ndarray) -> ContrastiveBatch:
        idx = self.order[self.start[choice][:, None] + picks]
        return _contrastive_batch(self.ds, self.states, idx, self.rtg_scale,
                                  torch.from_numpy(self.bucket[choice]))


class TrajectoryWindowSampler(_HostDraws):
    """Reference code (docs/fidelity.md items 1 and 18): classes are windows of one trajectory.

    B_C trajectories uniformly with replacement; a start uniform in [0, T-1-m]; a window of
    `window` steps, left-padded (state 0, action -10, rtg 0, as the code pads); `m` positions
    drawn with replacement from the whole window (padding included when `include_padding`,
    otherwise from its real steps only).
    """

    PAD_ACTION = -10.0

    def __init__(self, ds: OfflineDataset, window: int, batch_size: int, rtg_scale: float,
                 samples_per_class: int = 3, include_padding: bool = True, state_eps: float = 1e-6,
                 seed: int = 0, states: _StateSource | None = None) -> None:
        self.ds, self.window, self.B, self.m = ds, window, batch_size, samples_per_class
        self.rtg_scale, self.include_padding = rtg_scale, include_padding
        self.keep = np.flatnonzero(ds.episode_lengths > samples_per_class)
        if len(self.keep) == 0:
            raise ValueError(f"dataset '{ds.name}': no trajectory longer than {samples_per_class}")
        self.states = states or _StateSource(ds, state_eps)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> ContrastiveBatch:
        return self.batch(*self.draw())

    def draw(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The batch's random part: each class's trajectory, its window's start and the `m`
        positions drawn in the window."""
        ds, W, B, m = self.ds, self.window, self.B, self.m
        ep = self.keep[self.rng.integers(len(self.keep), size=B)]
        length = ds.episode_lengths[ep]
        si = (self.rng.random(B) * (length - m)).astype(np.int64)  # [0, T-1-m]
        pad = W - np.minimum(W, length - si)
        if self.include_padding:
            pos = self.rng.integers(W, size=(B, m))
        else:
            pos = pad[:, None] + (self.rng.random((B, m)) * (W - pad)[:, None]).astype(np.int64)
        return ep, si, pos

    def batch(self, ep: np.ndarray, si: np.ndarray, pos: np.ndarray) -> ContrastiveBatch:
        ds, W, B = self.ds, self.window, len(ep)
        pad = W - np.minimum(W, ds.episode_lengths[ep] - si)
        padded = pos < pad[:, None]
        idx = ds.episode_starts[ep][:, None] + si[:, None] + (pos - pad[:, None])
        idx = np.where(padded, ds.episode_starts[ep][:, None], idx)
        batch = _contrastive_batch(ds, self.states, idx, self.rtg_scale,
                                   torch.arange(B, dtype=torch.int64))
        if padded.any():
            pad_positions(batch, torch.from_numpy(~padded), ds.discrete, self.PAD_ACTION)
        return batch


def pad_positions(batch: ContrastiveBatch, keep: torch.Tensor, discrete: bool, pad_action: float) -> None:
    """The reference code's padding where `keep` (B_C, m) is False: state 0, rtg 0, action
    `pad_action` (discrete: id 0)."""
    batch.states = batch.states * keep.reshape(*keep.shape, *([1] * (batch.states.dim() - keep.dim())))
    batch.returns_to_go = batch.returns_to_go * keep
    if discrete:
        batch.actions = batch.actions * keep
    else:
        pad = torch.full_like(batch.actions, pad_action)
        batch.actions = torch.where(keep[..., None], batch.actions, pad)


def _contrastive_batch(ds: OfflineDataset, states: _StateSource, idx: np.ndarray, rtg_scale: float,
                       labels: torch.Tensor) -> ContrastiveBatch:
    acts = torch.from_numpy(ds.actions[idx])
    return ContrastiveBatch(
        states=_model_states(states(idx)),
        actions=acts.long() if ds.discrete else acts.float(),
        returns_to_go=torch.from_numpy(ds.returns_to_go[idx] / np.float32(rtg_scale)).float(),
        labels=labels,
    )


def dataset_buckets(ds: OfflineDataset, num_buckets: int, scheme: str = "equal_width",
                    bucket_range: str = "data",
                    target_return: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return-bucket edges and the bucket id of every step's g_t (raw units).

    ``data``: edges over the dataset's [g_min, g_max] (paper §3). ``target``: [0, target + 1],
    the reference code's DT+Rot edges (docs/fidelity.md item 29)."""
    if bucket_range == "target":
        if target_return is None:
            raise ValueError("bucket_range='target' needs eval.target_return")
        # the code truncates these edges to integers (np.linspace(..., dtype=int)): small
        # targets (Breakout 90, Pong 20) get duplicate edges and so never-used buckets
        edges = np.linspace(0, float(target_return) + 1.0, num_buckets + 1).astype(np.int64).astype(
            np.float64)
    else:
        edges = bucket_edges(ds.returns_to_go, num_buckets, scheme)
    return edges, assign_buckets(ds.returns_to_go, edges)
