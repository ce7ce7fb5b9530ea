"""Batched return-conditioned rollouts: N episodes at once, one forward per step.

The protocol (episodes, seeds, greedy or sampled actions) is docs/fidelity.md's "Evaluation
protocol" note and items 23 and 27.

All live episodes of a group share the step index t, so the context window of every episode is
the same slice of preallocated buffers: no per-step allocation, one batched forward over the live
episodes, physics stepped only for episodes still running (unlike a gymnasium SyncVectorEnv,
which keeps stepping/resetting finished sub-envs).

Memory does not grow with the horizon: the buffers hold 2K steps, and when they fill, the last
K−1 steps move to the front (one copy every K+1 steps). Atari frames stay uint8 in them; the
model's CNN scales the window's frames to [0, 1] chunk by chunk: 10 Breakout episodes at the full
27,000-step horizon need 2·30 rows of 4×84×84 bytes each, not the 30 GB of float32 that a
whole-horizon history would (`benchmarks/atari_eval_memory.py`).

`batched=False` runs the same code one episode at a time; for a deterministic policy both give
the same returns for the same seeds (tests/condt/test_evaluate.py).

Batch invariance: CPU BLAS picks other kernels for tiny row counts (GEMV for one row, other
blockings below ~20 rows), whose results differ in the last bits, and MuJoCo amplifies such bits
into different episodes. The forward therefore runs on at least `min_rows` rows (live episodes,
padded by repeating one of them); measured here, GEMMs of 20+ rows agree to the bit. `min_rows=1`
gives the plain one-row loop (the benchmark's peer).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from condt.buckets import assign_buckets
from condt.data.catalog import DatasetSpec
from condt.envs import make_env


@dataclass
class PolicyInputs:
    """How raw observations and returns become model inputs (must match training)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    state_eps: float
    rtg_scale: float
    context_length: int
    max_ep_len: int
    frames: bool = False  # Atari: uint8 frame stacks scaled to [0, 1]
    bucket_edges: np.ndarray | None = None  # DT+Rot: buckets of the running target


@dataclass
class EvalResult:
    returns: np.ndarray
    lengths: np.ndarray
    normalized: np.ndarray
    seconds: float
    seeds: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        return {
            "eval/return_mean": float(self.returns.mean()),
            "eval/return_std": float(self.returns.std()),
            "eval/normalized_mean": float(self.normalized.mean()),
            "eval/length_mean": float(self.lengths.mean()),
        }


def evaluate(model: torch.nn.Module, spec: DatasetSpec, inputs: PolicyInputs, episodes: int,
             target_return: float, seed: int = 0, batched: bool = True, deterministic: bool = True,
             max_steps: int | None = None, normalize=None, device: str | torch.device = "cpu",
             progress: bool = False, min_rows: int = 32) -> EvalResult:
    """Roll out `episodes` episodes with env seeds ``seed * 10_000 + i``."""
    if episodes < 1:
        raise ValueError("evaluate needs at least one episode")
    seeds = [seed * 10_000 + i for i in range(episodes)]
    horizon = max_steps or spec.max_ep_len
    groups = [seeds] if batched else [[s] for s in seeds]
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    returns, lengths = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc="eval", unit="ep", leave=False)
    try:
        for group in groups:
            r, n = _rollout_group(model, spec, inputs, group, target_return, horizon, deterministic,
                                  torch.device(device), min_rows)
            returns.append(r)
            lengths.append(n)
            if bar is not None:
                bar.update(len(group))
    finally:
        model.train(was_training)
        if bar is not None:
            bar.close()
    ret = np.concatenate(returns)
    norm = np.asarray([normalize(x) for x in ret]) if normalize else np.full_like(ret, np.nan)
    return EvalResult(ret, np.concatenate(lengths), norm, time.perf_counter() - t0, seeds)


@torch.inference_mode()
def _rollout_group(model, spec: DatasetSpec, inp: PolicyInputs, seeds: list[int], target: float,
                   horizon: int, deterministic: bool, device: torch.device,
                   min_rows: int = 32) -> tuple[np.ndarray, np.ndarray]:
    n, K = len(seeds), inp.context_length
    atari = spec.domain == "atari"  # frame stacks and up-to-30 no-op starts, as DT's Atari eval
    # the Atari base env counts raw frames (frameskip=1 under the preprocessing wrapper), so its
    # horizon is left to ALE (108k frames) and the loop below stops at `horizon` agent steps
    envs = [make_env(spec, frame_stack=4 if atari else 1, noop_max=30 if atari else 0,
                     **({} if atari else {"max_episode_steps": horizon})) for _ in seeds]
    obs0 = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    discrete = spec.discrete
    state_shape = tuple(np.asarray(obs0[0]).shape)
    act_dim = int(envs[0].action_space.n) if discrete else int(envs[0].action_space.shape[0])
    cap = 2 * K  # rows of the rolling buffers: the window is the last min(t + 1, K) of them
    frames = inp.frames
    states = torch.zeros((n, cap, *state_shape), dtype=torch.uint8 if frames else torch.float32,
                         device=device)
    actions = (torch.zeros((n, cap), dtype=torch.long, device=device) if discrete
               else torch.zeros((n, cap, act_dim), device=device))
    rtg = torch.zeros((n, cap), device=device)
    timesteps = torch.zeros((n, cap), dtype=torch.long, device=device)
    buckets = torch.zeros((n, cap), dtype=torch.long, device=device)
    buffers = (states, actions, rtg, timesteps, buckets)
    mean = torch.as_tensor(inp.state_mean, device=device)
    scale = torch.as_tensor(inp.state_std + inp.state_eps, device=device)

    def to_state(o) -> torch.Tensor:  # one observation or a stack of them, as stored
        x = torch.as_tensor(np.asarray(o), device=device)
        return x.to(torch.uint8) if frames else (x.float() - mean) / scale

    raw_rtg = np.full(n, float(target))
    ep_return = np.zeros(n)
    ep_len = np.zeros(n, dtype=np.int64)
    live = np.ones(n, dtype=bool)
    rngs = [np.random.default_rng(s) for s in seeds]  # per-episode: same draws batched or not
    last_timestep = inp.max_ep_len - 1  # the timestep table's last row: later steps reuse it
    row = 0  # the buffer row of step t
    states[:, 0] = to_state(np.stack([np.asarray(o) for o in obs0]))
    rtg[:, 0] = float(target) / inp.rtg_scale
    if inp.bucket_edges is not None:
        buckets[:, 0] = torch.from_numpy(assign_buckets(raw_rtg, inp.bucket_edges))
    obs_next = np.zeros((n, *state_shape), dtype=np.asarray(obs0[0]).dtype)
    rewards = np.zeros(n)
    for t in range(horizon):
        live_idx = np.flatnonzero(live)
        n_live = len(live_idx)
        padded = np.concatenate([live_idx, np.full(max(0, min_rows - n_live), live_idx[0])])
        rows = torch.from_numpy(padded).to(device)
        # the real steps only: before step K-1 the window is shorter instead of left-padded, so
        # no padding mask is needed (SDPA's causal path) and the first steps cost less
        window = slice(max(0, row - K + 1), row + 1)
        out = model(states[rows, window], actions[rows, window], rtg[rows, window],
                    timesteps[rows, window], mask=None,
                    buckets=buckets[rows, window] if inp.bucket_edges is not None else None,
                    last_only=True)
        out = out[:n_live].float()
        if discrete:
            if deterministic:
                act = out.argmax(-1).cpu().numpy()
            else:
                probs = torch.softmax(out, -1).cpu().numpy().astype(np.float64)
                cdf = np.cumsum(probs, axis=-1)
                u = np.array([rngs[i].random() for i in live_idx])
                act = np.minimum((cdf < (u * cdf[:, -1])[:, None]).sum(-1), out.shape[-1] - 1)
        else:
            act = out.cpu().numpy()
        done = np.zeros(n_live, dtype=bool)
        for j, i in enumerate(live_idx):  # the physics; all bookkeeping below is one op per step
            o, r, term, trunc, _ = envs[i].step(act[j])
            obs_next[j], rewards[j], done[j] = o, r, term or trunc
        r = rewards[:n_live]
        ep_return[live_idx] += r
        ep_len[live_idx] += 1
        raw_rtg[live_idx] -= r
        li = torch.from_numpy(live_idx).to(device)
        actions[li, row] = torch.as_tensor(act, device=device).to(actions.dtype)
        done |= t + 1 >= horizon
        live[live_idx[done]] = False
        if not live.any():
            break
        if row + 1 == cap:  # full: keep the last K-1 steps, at the front
            for buf in buffers:
                buf[:, : K - 1] = buf[:, cap - K + 1:].clone()
            row = K - 2
        go = ~done
        ci = li[torch.from_numpy(go).to(device)]
        states[ci, row + 1] = to_state(obs_next[:n_live][go])
        rtg[ci, row + 1] = rtg[ci, row] - torch.as_tensor(r[go] / inp.rtg_scale, dtype=torch.float32,
                                                          device=device)
        timesteps[ci, row + 1] = min(t + 1, last_timestep)
        if inp.bucket_edges is not None:
            buckets[:, row + 1] = torch.from_numpy(assign_buckets(raw_rtg, inp.bucket_edges))
        row += 1
    for env in envs:
        env.close()
    return ep_return, ep_len
