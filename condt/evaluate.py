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

Caches (`cache=True`, the default): what does not change as the window rolls is computed once
per step, when its step arrives, and kept in a buffer beside the window (rolled with it). Layout
dt (gym): each step's GPT input tokens, and the first block's q, k, v of them (with 2+ blocks);
both are per token, as the tokens carry their own timestep and no position in the window.
While the window grows (its first K steps, before any step leaves it), an older token's
outputs in every block are final (causal attention, per-token layers), so each step runs only its
new tokens through the blocks against the keys and values kept from earlier steps
(`condt.models.fast.blocks.extend`, on the CPU fast path with the C++ kernels: their attention
keeps a row's bits in any call). Atari's minGPT layout places tokens by window position, so there
it is the state embedding of each frame stack (the Nature CNN's output): the CNN sees one new
frame stack per episode and step instead of the window's K. The same returns as recomputing
every window (tests/condt/test_evaluate.py, test_atari.py); `cache=False` recomputes (the
benchmarks' peer).

`batched=False` runs the same code one episode at a time; for a deterministic policy both give
the same returns for the same seeds (tests/condt/test_evaluate.py).

Lanes (`lanes`, the run's ``eval.lanes``, on Linux): a batched evaluation given several intra-op
threads splits its episodes into that many groups, each rolled out by its own process (forked, so
it shares the model's memory) on one thread (`condt.eval_lanes`). A group's forward then runs on
one core while another group steps its envs on the other: gymnasium's `env.step` is mostly Python
and a lone process, one thread, has nothing else to hide it behind (docs/performance.md, "Lanes").
Each group is a batched rollout of its own episodes, with their own seeds, so the returns are the
bits of one group's (tests/condt/test_evaluate.py). ``"auto"`` takes as many lanes as torch has
threads, as long as each lane gets `min_rows` episodes; trials pinned to one thread run one group,
as before. ``lanes=1`` evaluates in this process alone; `EvalResult.lanes` says how many ran.

Batch invariance: CPU BLAS picks other kernels for tiny row counts (GEMV for one row, other
blockings below ~20 rows), whose results differ in the last bits, and MuJoCo amplifies such bits
into different episodes. The forward therefore runs on at least `min_rows` rows (live episodes,
padded by repeating one of them); measured here, GEMMs of 20+ rows agree to the bit. A row's
place in the batch also picks the thread that computes it: on an AMD EPYC (Zen 4) SDPA's CPU
kernel gave the last layer's one-row query other bits on the second thread, so inference
attention takes baddbmm + softmax + bmm (`condt.models.fast.attention.manual_attention`), which agree on
both (tests/condt/test_fast_paths.py). `min_rows=1` gives the plain one-row loop (the
benchmark's peer).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from condt import mlflow_names as names
from condt.buckets import assign_buckets
from condt.data.catalog import DatasetSpec
from condt.envs import give_back, take_envs
from condt.eval_lanes import Lanes, lane_count, run_in_lanes, split
from condt.models.fast.blocks import extend, extend_usable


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
    lanes: int = 1  # the processes the episodes were rolled out in (`condt.eval_lanes`)

    def summary(self) -> dict[str, float]:
        return {
            names.EVAL_RETURN: float(self.returns.mean()),
            names.EVAL_RETURN_STD: float(self.returns.std()),
            names.EVAL_NORMALIZED: float(self.normalized.mean()),
            names.EVAL_LENGTH: float(self.lengths.mean()),
        }


def evaluate(model: torch.nn.Module, spec: DatasetSpec, inputs: PolicyInputs, episodes: int,
             target_return: float, seed: int = 0, batched: bool = True, deterministic: bool = True,
             max_steps: int | None = None, normalize=None, device: str | torch.device = "cpu",
             progress: bool = False, min_rows: int = 32, cache: bool = True,
             lanes: Lanes = "auto") -> EvalResult:
    """Roll out `episodes` episodes with env seeds ``seed * 10_000 + i``.

    `cache`: compute what does not change as the window rolls once per step instead of once per
    window (see the module docstring); the same returns either way. False recomputes every
    window in full (the benchmarks' peer). `lanes`: processes a batched evaluation's episodes are
    split over (module docstring); "auto" picks them from torch's threads, 1 runs one group."""
    if episodes < 1:
        raise ValueError("evaluate needs at least one episode")
    seeds = [seed * 10_000 + i for i in range(episodes)]
    horizon = max_steps or spec.max_ep_len
    device = torch.device(device)
    n_lanes = lane_count(lanes, episodes, min_rows) if batched and device.type == "cpu" else 1
    if not batched:
        groups = [[s] for s in seeds]
    else:
        groups = split(seeds, n_lanes)
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    returns, lengths = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc="eval", unit="ep", leave=False)
    jobs = [lambda g=g: _rollout_group(model, spec, inputs, g, target_return, horizon, deterministic,
                                       device, min_rows, cache) for g in groups]
    try:  # lanes: all groups at once, in forked processes; else one group after the other, here
        for r, n in run_in_lanes(jobs) if n_lanes > 1 else (job() for job in jobs):
            returns.append(r)
            lengths.append(n)
            if bar is not None:
                bar.update(len(r))
    finally:
        model.train(was_training)
        if bar is not None:
            bar.close()
    ret = np.concatenate(returns)
    norm = np.asarray([normalize(x) for x in ret]) if normalize else np.full_like(ret, np.nan)
    return EvalResult(ret, np.concatenate(lengths), norm, time.perf_counter() - t0, seeds, n_lanes)


@torch.inference_mode()
def _rollout_group(model, spec: DatasetSpec, inp: PolicyInputs, seeds: list[int], target: float,
                   horizon: int, deterministic: bool, device: torch.device,
                   min_rows: int = 32, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rollout = _Rollout(model, spec, inp, seeds, target, horizon, device, min_rows, cache)
    try:
        return rollout.run(deterministic)
    finally:
        rollout.close()


class _Rollout:
    """The episodes of one group, their rolling window and, with `cache`, what is per step beside
    it: each step's GPT tokens and first-block q, k, v (layout dt), or each step's state
    embedding (Atari's minGPT layout: each frame stack's Nature CNN runs once, when it arrives)."""

    def __init__(self, model, spec: DatasetSpec, inp: PolicyInputs, seeds: list[int], target: float,
                 horizon: int, device: torch.device, min_rows: int, cache: bool) -> None:
        self.model, self.inp, self.seeds, self.horizon = model, inp, seeds, horizon
        self.device, self.min_rows, self.target = device, min_rows, float(target)
        n, K = len(seeds), inp.context_length
        atari = spec.domain == "atari"  # frame stacks and up-to-30 no-op starts, as DT's Atari eval
        # the Atari base env counts raw frames (frameskip=1 under the preprocessing wrapper), so its
        # horizon is left to ALE (108k frames) and the loop stops at `horizon` agent steps
        self.spec = spec
        self.env_kwargs = {"frame_stack": 4 if atari else 1, "noop_max": 30 if atari else 0,
                           **({} if atari else {"max_episode_steps": horizon})}
        self.envs = take_envs(spec, len(seeds), **self.env_kwargs)  # kept between evaluations
        self.obs0 = [np.asarray(env.reset(seed=s)[0]) for env, s in zip(self.envs, seeds, strict=True)]
        self.discrete = spec.discrete
        self.state_shape = tuple(self.obs0[0].shape)
        space = self.envs[0].action_space
        act_dim = int(space.n) if self.discrete else int(space.shape[0])
        self.cap = cap = 2 * K  # rows of the rolling buffers: the window is the last min(t + 1, K)
        frames = inp.frames
        self.states = torch.zeros((n, cap, *self.state_shape),
                                  dtype=torch.uint8 if frames else torch.float32, device=device)
        self.actions = (torch.zeros((n, cap), dtype=torch.long, device=device) if self.discrete
                        else torch.zeros((n, cap, act_dim), device=device))
        self.rtg = torch.zeros((n, cap), device=device)
        self.timesteps = torch.zeros((n, cap), dtype=torch.long, device=device)
        self.buckets = torch.zeros((n, cap), dtype=torch.long, device=device)
        self.buffers = [self.states, self.actions, self.rtg, self.timesteps, self.buckets]
        # the caches (module docstring): each step's GPT input tokens and the first block's q, k, v
        # of them where tokens are per step (layout dt); else (Atari's minGPT layout) each step's
        # state embedding (the Nature CNN's output), computed once, when the step arrives
        self.tokens = self.qkv = self.state_emb = None
        self.grown: list[torch.Tensor] | None = None
        cache = cache and not torch.is_autocast_enabled(device.type)
        if cache and getattr(model, "tokens_are_per_step", False):
            m = model.tokens_per_step
            self.tokens = torch.zeros((n, cap, m, model.hidden), device=device)
            self.buffers.append(self.tokens)
            if len(model.transformer.blocks) > 1:
                self.qkv = torch.zeros((n, cap, m, 3 * model.hidden), device=device)
                self.buffers.append(self.qkv)
            # while the window grows (its first K steps), each step runs its new tokens alone
            # through the blocks (`blocks.extend`: exact, every older token's outputs are final);
            # blocks 1.. keep every token's keys and values here meanwhile (not rolled: the
            # phase ends before the buffers fill)
            if self.qkv is not None and extend_usable(model.transformer, self.tokens):
                self.grown = [torch.zeros((n, K * m, 2 * model.hidden), device=device)
                              for _ in model.transformer.blocks[1:]]
        elif cache and frames and hasattr(model, "embed_states"):
            self.state_emb = torch.zeros((n, cap, model.hidden), device=device)
            self.buffers.append(self.state_emb)
        self.mean = torch.as_tensor(inp.state_mean, device=device)
        self.scale = torch.as_tensor(inp.state_std + inp.state_eps, device=device)

    def close(self) -> None:
        give_back(self.spec, self.envs, **self.env_kwargs)

    def _to_state(self, o: np.ndarray) -> torch.Tensor:
        """A stack of observations as stored: uint8 frames, or normalised float states."""
        x = torch.as_tensor(o, device=self.device)
        return x.to(torch.uint8) if self.inp.frames else (x.float() - self.mean) / self.scale

    def _padded(self, idx: np.ndarray) -> torch.Tensor:
        """Row indices `idx`, padded to `min_rows` by repeating the first (batch invariance)."""
        padded = np.concatenate([idx, np.full(max(0, self.min_rows - len(idx)), idx[0])])
        return torch.from_numpy(padded).to(self.device)

    def _rows(self, live_idx: np.ndarray) -> torch.Tensor | slice:
        """The buffers' rows a forward reads for the live episodes `live_idx`: every row, as a
        slice (the windows are then views of the buffers, not copies: the same values), while all
        episodes live and they fill `min_rows`; else their indices padded (`_padded`)."""
        if len(live_idx) == len(self.seeds) >= self.min_rows:
            return slice(None)
        return self._padded(live_idx)

    def _write_states(self, idx: np.ndarray, row: int, obs: np.ndarray) -> None:
        """Store the observations `obs` of episodes `idx` at buffer row `row`, and their state
        embeddings where the cache is on (computed over at least `min_rows` rows, as the forward)."""
        li = torch.from_numpy(idx).to(self.device)
        self.states[li, row] = self._to_state(obs)
        if self.state_emb is not None and len(idx):
            rows = self._padded(np.arange(len(idx)))
            self.state_emb[li, row] = self.model.embed_states(self.states[li, row][rows])[: len(idx)]

    def _embed_step(self, idx: np.ndarray, row: int) -> None:
        """The token cache: step `row`'s tokens (and their first-block q, k, v) of episodes `idx`,
        from what the buffers hold at that row, computed over at least `min_rows` rows. Called when
        a step arrives (its action a placeholder: the forward drops the window's last action
        token) and again once its action is known."""
        if self.tokens is None or len(idx) == 0:
            return
        li = torch.from_numpy(idx).to(self.device)
        rows = self._padded(idx)
        x = self.model.step_tokens(self.states[rows, row], self.actions[rows, row], self.rtg[rows, row],
                                   self.timesteps[rows, row], self.buckets[rows, row]
                                   if self.inp.bucket_edges is not None else None)
        self.tokens[li, row] = x[: len(idx)]
        if self.qkv is not None:
            self.qkv[li, row] = self.model.first_qkv(x)[: len(idx)]

    def _forward(self, live_idx: np.ndarray, row: int, t: int) -> torch.Tensor:
        """The model's action output for step t (at buffer row `row`) of the live episodes,
        (n_live, act_dim)."""
        rows = self._rows(live_idx)
        K = self.inp.context_length
        if self.grown is not None and t < K:  # the window still grows: its new tokens alone
            return self._forward_new_tokens(live_idx, rows, t)
        # the real steps only: before step K-1 the window is shorter instead of left-padded, so
        # no padding mask is needed (SDPA's causal path) and the first steps cost less
        window = slice(max(0, row - K + 1), row + 1)
        if self.tokens is not None:
            x = self.tokens[rows, window].flatten(1, 2)
            qkv = None if self.qkv is None else self.qkv[rows, window].flatten(1, 2)
            return self.model.act_from_tokens(x, qkv)[: len(live_idx)].float()
        cached = self.state_emb is not None
        out = self.model(None if cached else self.states[rows, window], self.actions[rows, window],
                         self.rtg[rows, window], self.timesteps[rows, window], mask=None,
                         buckets=self.buckets[rows, window] if self.inp.bucket_edges is not None else None,
                         last_only=True,
                         **({"state_embeddings": self.state_emb[rows, window]} if cached else {}))
        return out[: len(live_idx)].float()

    def _forward_new_tokens(self, live_idx: np.ndarray, rows: torch.Tensor | slice, t: int) -> torch.Tensor:
        """Step t < K: the window is steps 0..t (row = t), T = m(t+1) - 1 tokens (the last action
        dropped); step t-1's forward took the first P = m·t - 1 of them through the blocks."""
        m = self.model.tokens_per_step
        T, P = m * (t + 1) - 1, max(0, m * t - 1)
        x = self.tokens[rows, : t + 1].flatten(1, 2)[:, P:T]
        qkv = self.qkv[rows, : t + 1].flatten(1, 2)[:, :T]
        h, new_kv = extend(self.model.transformer, x, qkv, [g[rows, :P] for g in self.grown])
        li = torch.from_numpy(live_idx).to(self.device)
        for g, kv in zip(self.grown, new_kv, strict=True):
            g[li, P:T] = kv[: len(live_idx)]
        return self.model.predict_action(h)[: len(live_idx)].float()

    def _choose(self, out: torch.Tensor, live_idx: np.ndarray, deterministic: bool,
                rngs: list[np.random.Generator]) -> np.ndarray:
        """Actions from the model's output: argmax or sampled logits (discrete), else the output."""
        if not self.discrete:
            return out.cpu().numpy()
        if deterministic:
            return out.argmax(-1).cpu().numpy()
        probs = torch.softmax(out, -1).cpu().numpy().astype(np.float64)
        cdf = np.cumsum(probs, axis=-1)
        u = np.array([rngs[i].random() for i in live_idx])
        return np.minimum((cdf < (u * cdf[:, -1])[:, None]).sum(-1), out.shape[-1] - 1)

    def _physics(self, live_idx: np.ndarray, act: np.ndarray, obs_next: np.ndarray,
                 rewards: np.ndarray) -> np.ndarray:
        """Step the live episodes' envs; fills obs_next and rewards, returns done (n_live,).
        (Stepping them from two threads gained nothing here: docs/performance.md.)"""
        done = np.zeros(len(live_idx), dtype=bool)
        for j, i in enumerate(live_idx):
            o, r, term, trunc, _ = self.envs[i].step(act[j])
            obs_next[j], rewards[j], done[j] = o, r, term or trunc
        return done

    def _roll(self) -> int:
        """The buffers are full: keep the last K-1 steps, at the front. Returns the new row."""
        K = self.inp.context_length
        for buf in self.buffers:
            buf[:, : K - 1] = buf[:, self.cap - K + 1:].clone()
        return K - 2

    def run(self, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
        n, inp = len(self.seeds), self.inp
        raw_rtg = np.full(n, self.target)
        ep_return, ep_len = np.zeros(n), np.zeros(n, dtype=np.int64)
        live = np.ones(n, dtype=bool)
        rngs = [np.random.default_rng(s) for s in self.seeds]  # per-episode: same draws batched or not
        last_timestep = inp.max_ep_len - 1  # the timestep table's last row: later steps reuse it
        row = 0  # the buffer row of step t
        self._write_states(np.arange(n), 0, np.stack(self.obs0))
        self.rtg[:, 0] = self.target / inp.rtg_scale
        if inp.bucket_edges is not None:
            self.buckets[:, 0] = torch.from_numpy(assign_buckets(raw_rtg, inp.bucket_edges))
        self._embed_step(np.arange(n), 0)
        obs_next = np.zeros((n, *self.state_shape), dtype=self.obs0[0].dtype)
        rewards = np.zeros(n)
        for t in range(self.horizon):
            live_idx = np.flatnonzero(live)
            n_live = len(live_idx)
            act = self._choose(self._forward(live_idx, row, t), live_idx, deterministic, rngs)
            done = self._physics(live_idx, act, obs_next, rewards)  # all bookkeeping: one op a step
            r = rewards[:n_live]
            ep_return[live_idx] += r
            ep_len[live_idx] += 1
            raw_rtg[live_idx] -= r
            li = torch.from_numpy(live_idx).to(self.device)
            self.actions[li, row] = torch.as_tensor(act, device=self.device).to(self.actions.dtype)
            done |= t + 1 >= self.horizon
            self._embed_step(live_idx[~done], row)  # the step's action token, now known
            live[live_idx[done]] = False
            if not live.any():
                break
            if row + 1 == self.cap:
                row = self._roll()
            go = ~done
            ci = li[torch.from_numpy(go).to(self.device)]
            self._write_states(live_idx[go], row + 1, obs_next[:n_live][go])
            self.rtg[ci, row + 1] = self.rtg[ci, row] - torch.as_tensor(
                r[go] / inp.rtg_scale, dtype=torch.float32, device=self.device)
            self.timesteps[ci, row + 1] = min(t + 1, last_timestep)
            if inp.bucket_edges is not None:
                self.buckets[:, row + 1] = torch.from_numpy(assign_buckets(raw_rtg, inp.bucket_edges))
            self._embed_step(live_idx[go], row + 1)
            row += 1
        return ep_return, ep_len
