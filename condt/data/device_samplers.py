"""The samplers of `condt.data.samplers`, run on the training device: on a GPU the dataset's
tables live in its memory and every batch is drawn and gathered there, so a training step neither
copies a batch from the host nor waits for it.

Each device sampler wraps its host sampler (the same episodes kept, weights, buckets and batch
sizes: one place decides them) and replaces two things:

* the draws: a `torch.Generator` on the device instead of numpy's, drawing from the same
  distributions (episodes by weight with replacement, a uniform start, B_C distinct buckets with
  `m` distinct members each, uniform window positions), tested against the host samplers'
  frequencies on the CPU (tests/condt/test_samplers.py);
* the gathers: torch indexing into the device tables instead of numpy's. Given the same draws a
  device batch holds the host batch's values bit for bit (the tables are the host's arrays, made
  with the same numpy ops, moved): the same test checks that on the CPU.

Nothing here reads a value back to the host (no `.item()`, no data-dependent shapes, no
``if tensor.any()``), so sampling never synchronises with the device. The CPU keeps the host
samplers: numpy's generators are what its checkpoints and bit-identical resumes are made of.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from condt.data.samplers import (
    Batch,
    ContrastiveBatch,
    DTBatchSampler,
    ReturnBucketSampler,
    TrajectoryWindowSampler,
    _StateSource,
    pad_positions,
)
from condt.data.trajectories import OfflineDataset


class DeviceTables:
    """What the samplers gather from, as tensors on `device`: the normalised states (vector
    states) or the uint8 frames and each step's episode start (frame stacks), the actions, the
    scaled returns-to-go, the clamped timesteps and the DT+Rot buckets."""

    def __init__(self, ds: OfflineDataset, states: _StateSource, rtg_scale: float, max_ep_len: int,
                 device: torch.device | str, bucket_ids: np.ndarray | None = None) -> None:
        self.device = device = torch.device(device)
        self.discrete, self.state_dims = ds.discrete, len(ds.state_shape)

        def put(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        self.table = None if states.table is None else states.table.to(device)
        self.frames = self.frame_start = self.frame_offsets = None
        if states.table is None:  # frame stacks, built per batch as `OfflineDataset.frames` does
            self.frames = put(ds.observations)
            self.frame_start = put(ds.episode_starts[ds.episode_index])
            self.frame_offsets = torch.arange(-(ds.frame_stack - 1), 1, device=device)
        self.actions = put(ds.actions.astype(np.int64) if ds.discrete else ds.actions.astype(np.float32))
        # the host samplers' elementwise ops, done once on the whole table: a gather of these is
        # the host's gather-then-op, bit for bit
        self.returns_to_go = put(ds.returns_to_go / np.float32(rtg_scale))
        self.timesteps = put(np.minimum(ds.timesteps, max_ep_len - 1))
        self.buckets = None if bucket_ids is None else put(np.asarray(bucket_ids, dtype=np.int64))
        self.episode_starts, self.episode_lengths = put(ds.episode_starts), put(ds.episode_lengths)

    def states(self, idx: torch.Tensor) -> torch.Tensor:
        """Model inputs for flat indices `idx` (any shape), as `_StateSource` gives them."""
        if self.table is not None:
            return self.table.index_select(0, idx.reshape(-1)).reshape(*idx.shape, -1)
        stack = torch.maximum(idx[..., None] + self.frame_offsets, self.frame_start[idx][..., None])
        return self.frames[stack]

    def state_mask(self, keep: torch.Tensor) -> torch.Tensor:
        """`keep` (B, n) shaped to multiply states (B, n, *S)."""
        return keep.reshape(*keep.shape, *([1] * self.state_dims))

    def contrastive_batch(self, idx: torch.Tensor, labels: torch.Tensor) -> ContrastiveBatch:
        states = self.states(idx)
        return ContrastiveBatch(states if states.dtype == torch.uint8 else states.float(),
                                self.actions[idx], self.returns_to_go[idx], labels)


class _DeviceDraws:
    """A device generator seeded once, whose state goes into checkpoints."""

    def __init__(self, device: torch.device, seed: int) -> None:
        self.device = device
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(int(seed))

    def uniform(self, *shape: int) -> torch.Tensor:
        """Uniform float64 in [0, 1): scaled by a length and truncated, a uniform integer below it
        (as the host samplers' ``(rng.random(n) * length).astype(int64)``)."""
        return torch.rand(shape, generator=self.generator, device=self.device, dtype=torch.float64)

    def integers(self, high: int, *shape: int) -> torch.Tensor:
        return torch.randint(high, shape, generator=self.generator, device=self.device)

    def rng_state(self) -> dict[str, Any]:
        return {"torch_generator": self.generator.get_state()}

    def set_rng_state(self, state: Any) -> bool:
        """Restore a state `rng_state` made; False (and nothing changed) for another kind's."""
        if not isinstance(state, dict) or "torch_generator" not in state:
            return False
        self.generator.set_state(state["torch_generator"].cpu())
        return True


class DeviceDTBatchSampler(_DeviceDraws):
    """`DTBatchSampler`'s (B, K) windows, drawn and gathered on the device."""

    def __init__(self, host: DTBatchSampler, tables: DeviceTables, seed: int) -> None:
        super().__init__(tables.device, seed)
        self.tables, self.K, self.B = tables, host.K, host.B
        self.keep = torch.from_numpy(host.keep).to(self.device)
        cdf = np.cumsum(host.p)
        self.cdf = torch.from_numpy(cdf / cdf[-1]).to(self.device)

    def draw(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Episodes by weight, with replacement, as numpy's ``choice(p=...)`` draws them (a
        uniform number looked up in the weights' cumulative sum), then the window's end."""
        pick = torch.searchsorted(self.cdf, self.uniform(self.B), right=True)
        ep = self.keep[pick.clamp_(max=len(self.keep) - 1)]
        return ep, (self.uniform(self.B) * self.tables.episode_lengths[ep]).long()

    def sample(self) -> Batch:
        return self.batch(*self.draw())

    def batch(self, ep: torch.Tensor, si: torch.Tensor) -> Batch:
        t, K = self.tables, self.K
        start = t.episode_starts[ep][:, None]
        pad = (K - torch.clamp(t.episode_lengths[ep] - si, max=K))[:, None]
        k = torch.arange(K, device=self.device)[None, :]
        mask = k >= pad
        idx = torch.where(mask, start + si[:, None] + (k - pad), start)  # masked steps: any index
        acts = t.actions[idx] * (mask if t.discrete else mask[..., None])
        states = t.states(idx) * t.state_mask(mask)
        buckets = None if t.buckets is None else t.buckets[idx] * mask
        return Batch(states if states.dtype == torch.uint8 else states.float(), acts,
                     t.returns_to_go[idx] * mask, t.timesteps[idx] * mask, mask, buckets)


class DeviceReturnBucketSampler(_DeviceDraws):
    """`ReturnBucketSampler`'s Alg. 2 batches, drawn and gathered on the device."""

    def __init__(self, host: ReturnBucketSampler, tables: DeviceTables, seed: int) -> None:
        super().__init__(tables.device, seed)
        self.tables, self.B, self.m = tables, host.B, host.m
        self.order, self.bucket, self.start, self.count = (
            torch.from_numpy(np.asarray(a, dtype=np.int64)).to(self.device)
            for a in (host.order, host.bucket, host.start, host.count))

    def draw(self) -> tuple[torch.Tensor, torch.Tensor]:
        """B_C distinct buckets (a uniformly random ordered subset, as numpy's choice without
        replacement), then the host sampler's skip-over picks of `m` distinct members."""
        # the first B of a uniformly random order (sorting uniform keys: no read-back, any device)
        choice = torch.argsort(self.uniform(len(self.bucket)))[: self.B]
        count = self.count[choice]
        picks = torch.zeros((self.B, self.m), dtype=torch.int64, device=self.device)
        for j in range(self.m):
            r = (self.uniform(self.B) * (count - j)).long()
            prev = torch.sort(picks[:, :j], dim=1).values
            for q in range(j):
                r += (r >= prev[:, q]).long()
            picks[:, j] = r
        return choice, picks

    def sample(self) -> ContrastiveBatch:
        return self.batch(*self.draw())

    def batch(self, choice: torch.Tensor, picks: torch.Tensor) -> ContrastiveBatch:
        idx = self.order[self.start[choice][:, None] + picks]
        return self.tables.contrastive_batch(idx, self.bucket[choice])


class DeviceTrajectoryWindowSampler(_DeviceDraws):
    """`TrajectoryWindowSampler`'s window classes, drawn and gathered on the device. The padded
    positions are masked whether or not the batch has any (the host's ``if padded.any()`` would
    read the device): the same values either way."""

    def __init__(self, host: TrajectoryWindowSampler, tables: DeviceTables, seed: int) -> None:
        super().__init__(tables.device, seed)
        self.tables, self.window, self.B, self.m = tables, host.window, host.B, host.m
        self.include_padding = host.include_padding
        self.pad_action = host.PAD_ACTION
        self.keep = torch.from_numpy(host.keep).to(self.device)

    def draw(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        t, W, B, m = self.tables, self.window, self.B, self.m
        ep = self.keep[self.integers(len(self.keep), B)]
        length = t.episode_lengths[ep]
        si = (self.uniform(B) * (length - m)).long()
        pad = W - torch.clamp(length - si, max=W)
        if self.include_padding:
            pos = self.integers(W, B, m)
        else:
            pos = pad[:, None] + (self.uniform(B, m) * (W - pad)[:, None]).long()
        return ep, si, pos

    def sample(self) -> ContrastiveBatch:
        return self.batch(*self.draw())

    def batch(self, ep: torch.Tensor, si: torch.Tensor, pos: torch.Tensor) -> ContrastiveBatch:
        t, W, B = self.tables, self.window, len(ep)
        start = t.episode_starts[ep][:, None]
        pad = (W - torch.clamp(t.episode_lengths[ep] - si, max=W))[:, None]
        keep = pos >= pad
        idx = torch.where(keep, start + si[:, None] + (pos - pad), start)
        batch = t.contrastive_batch(idx, torch.arange(B, dtype=torch.int64, device=self.device))
        pad_positions(batch, keep, t.discrete, self.pad_action)
        return batch


def on_device(sampler: DTBatchSampler | ReturnBucketSampler | TrajectoryWindowSampler,
              tables: DeviceTables, seed: int):
    """The device sampler of a host sampler, drawing from a generator seeded with `seed`."""
    kind = {DTBatchSampler: DeviceDTBatchSampler, ReturnBucketSampler: DeviceReturnBucketSampler,
            TrajectoryWindowSampler: DeviceTrajectoryWindowSampler}[type(sampler)]
    return kind(sampler, tables, seed)
