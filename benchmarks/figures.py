"""Speed measurements as ratios against a peer measured in the same run (what `make bench` runs).

    .venv/bin/python benchmarks/figures.py train-step|step-bounds|overhead|eval|sweep|atari-eval|all
        [--json] [--reps N] [--steady-s S] [--bf16-linear fast|plain] [--input-grad auto|onednn|aten]
        [--weight-grad auto|onednn|aten]

`--bf16-linear plain`, `--input-grad` and `--weight-grad` take the fast path's other kernels on any CPU, for
comparison (`condt.models.fast.capability`'s overrides).

Every figure is the median of `--reps` repetitions, with min and max; `ratio` is a speed-up
(higher is better): the peer's median over ours, printed with the min / median / max of the
per-repetition ratios (ours and the peer alternate, so repetition i of each ran side by side).
Each figure names the CPU it ran on and its target, and says whether it met it. Before and
after the figures the header says how steady the host's speed was (`common.host_steadiness`: the
spread of back-to-back matmul samples; a p90 / p10 far above 1 says the host, not the code, moves
the figures). The targets:
train step fp32 2.5x and bf16 5x the pipeline peer, evaluation 8x sequential or at most 1.1x
its limit (physics + forwards at the matmul peak, where the CPU's peak makes 8x impossible),
sweep scaling 1.9x, Atari evaluation 4x the evaluation that recomputes the Nature CNN.

The train-step peer needs the `bench` extra (transformers). The header names
the CPU (model, ISA flags, bf16/AMX support: `common.cpu_header`); a figure this CPU cannot run
(bf16 without oneDNN's fused bf16 linear or native bf16 instructions, e.g. an AVX2-only CPU)
says "not supported on this CPU" and the other figures run.

Peers:
* train-step: `transformers.DecisionTransformerModel` (the original DT architecture as a pip
  package, same config) fed by a per-sample Python batch loop that behaves like the reference
  code's `get_batch` (draw a trajectory by length, slice, left-pad, normalise, stack).
* eval: the same model and seeds, one episode at a time with a batch-1 forward that recomputes
  every window (no caches).
* atari-eval: the same Breakout evaluation with the Nature CNN recomputed over every window
  (`evaluate(cache=False)`, the evaluation before the frame-embedding cache).
* sweep: the same trials run one after the other with the same resources (and, as context,
  with both cores each, and concurrently without thread pinning).
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, is_dataclass, replace
from typing import Any, Callable

import numpy as np
import torch
from common import (
    add_fast_path_overrides,
    apply_fast_path_overrides,
    bf16_supported,
    cpu_header,
    cpu_info,
    cpu_short,
    host_steadiness,
    interleaved,
    rollout_dataset,
    steadiness_line,
)

from condt.config import RunConfig
from condt.models.fast.linear import linear  # oneDNN's linear where this CPU runs it


@dataclass
class Figure:
    name: str
    unit: str
    ours: float
    peer: float
    ratio: float
    target: float
    ours_range: tuple[float, float] = (0.0, 0.0)
    peer_range: tuple[float, float] = (0.0, 0.0)
    note: str = ""
    supported: bool = True  # False: this CPU cannot run it (no numbers; it neither passes nor fails)
    ratio_range: tuple[float, float] = (0.0, 0.0)  # min and max of the per-repetition ratios
    ratio_median: float = 0.0  # median of the per-repetition ratios
    # a second way to pass: ours within `limit_factor` x `limit` (same unit as ours), for a
    # figure whose target the CPU's own limit may rule out
    limit: float = 0.0
    limit_factor: float = 0.0
    # ours over the limit per repetition, each limit measured in its repetition (beside ours):
    # where given, the median of these is what passes, not ours' median over one limit
    limit_ratios: tuple[float, ...] = ()
    cpu: str = ""  # the CPU it ran on (`report` fills it in)

    @classmethod
    def unsupported(cls, name: str, unit: str, target: float, why: str) -> Figure:
        return cls(name, unit, 0.0, 0.0, 0.0, target, note=f"not supported on this CPU: {why}",
                   supported=False)

    @property
    def passed(self) -> bool:
        if self.limit_ratios:
            within_limit = statistics.median(self.limit_ratios) <= self.limit_factor
        else:
            within_limit = self.limit > 0 and self.ours <= self.limit_factor * self.limit
        return self.supported and (self.ratio >= self.target or within_limit)

    def target_text(self) -> str:
        text = f">= {self.target:g}x"
        if self.limit_ratios:
            lo, med, hi = min(self.limit_ratios), statistics.median(self.limit_ratios), max(self.limit_ratios)
            text += (f" or <= {self.limit_factor:g}x its limit (median {self.limit:.2f} {self.unit}; "
                     f"ours over the limit of its repetition {lo:.2f} / {med:.2f} / {hi:.2f})")
        elif self.limit > 0:
            text += f" or <= {self.limit_factor:g}x its limit ({self.limit:.2f} {self.unit})"
        return text

    def row(self) -> dict[str, Any]:
        return {"name": self.name, "unit": self.unit, "ours": round(self.ours, 4),
                "peer": round(self.peer, 4), "ratio": round(self.ratio, 3), "target": self.target,
                "pass": self.passed, "ours_min_max": [round(x, 4) for x in self.ours_range],
                "peer_min_max": [round(x, 4) for x in self.peer_range], "note": self.note,
                "supported": self.supported, "ratio_min_median_max": [
                    round(x, 3) for x in (self.ratio_range[0], self.ratio_median, self.ratio_range[1])],
                "target_text": self.target_text(), "limit": round(self.limit, 4),
                "limit_ratios": [round(x, 3) for x in self.limit_ratios], "cpu": self.cpu}


def _med(xs: list[float]) -> tuple[float, tuple[float, float]]:
    return statistics.median(xs), (min(xs), max(xs))


def _paired(name: str, unit: str, ours: list[float], peer: list[float], target: float,
            note: str = "", scale: float = 1.0, **extra: Any) -> Figure:
    """A figure from the per-repetition times of ours and the peer (repetition i of each ran side
    by side): medians with min and max, scaled by `scale` for printing (e.g. 1e3 for ms), the
    ratio of the medians, and the min / median / max of the per-repetition ratios."""
    (o, o_rng), (p, p_rng) = _med(ours), _med(peer)
    ratios = [b / a for a, b in zip(ours, peer, strict=True)]
    r_med, r_rng = _med(ratios)
    return Figure(name, unit, o * scale, p * scale, p / o, target, tuple(x * scale for x in o_rng),
                  tuple(x * scale for x in p_rng), note, ratio_range=r_rng, ratio_median=r_med,
                  **extra)


@functools.lru_cache(maxsize=None)
def matmul_peak(dtype: torch.dtype, n: int = 1024, reps: int = 5) -> float:
    """Plain matmul GFLOP/s on this machine (the roofline the train step is measured against):
    the faster of ATen's `mm` and the fast path's `linear` (oneDNN's where this CPU runs it in
    `dtype`), alternating. On an AMD CPU with AVX-512 ATen's
    fp32 `mm` is MKL's AVX2 code and oneDNN's linear the faster (Zen 4: 110-183 against
    63-126 GFLOP/s), so `mm` alone would make the bound and the evaluation's limit too easy."""
    res = interleaved(peak_candidates(dtype, n), reps, 10)
    return max(2 * n ** 3 / statistics.median(ts) / 1e9 for ts in res.values())


def peak_now(dtype: torch.dtype, n: int = 1024, inner: int = 20) -> float:
    """The matmul peak (`matmul_peak`) from one repetition of `inner` products each (about 0.3 s
    on 2 cores: longer than the host's sub-second swings, `common.host_steadiness`), for a figure
    that measures its limit beside each of its own repetitions."""
    res = interleaved(peak_candidates(dtype, n), 1, inner, warmup=1)
    return max(2 * n ** 3 / ts[0] / 1e9 for ts in res.values())


def peak_candidates(dtype: torch.dtype, n: int = 1024) -> dict[str, Callable[[], Any]]:
    """The two n x n x n products the matmul peak is the faster of (`matmul_peak`)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return {"mm": lambda: a @ b, "linear": lambda: linear(a, b)}


# -- the data ----------------------------------------------------------------------------------
def bench_dataset():
    return rollout_dataset(episodes=80, max_steps=400, seed=1)


def gym_config(variant: str, **overrides: Any) -> RunConfig:
    """The paper's gym config (K 20, h 128, 3 layers, 1 head, B 64, B_C 64), parallel mode."""
    base = {"train.pretrain_steps": 0, "train.beta": 0.1, "eval.episodes": 0,
            "eval.export_embeddings": False, "train.log_every": 10_000}
    return RunConfig(variant=variant, dataset="hopper-medium").with_overrides({**base, **overrides})


def make_trainer(cfg: RunConfig, ds):
    """A Trainer for `cfg` on `ds`, the preset fields resolved for that dataset."""
    from condt.experiment import resolve_config
    from condt.train import Trainer

    return Trainer(resolve_config(cfg, ds), ds)


# -- the reference-style peer ------------------------------------------------------------------
class ReferencePipeline:
    """HF DecisionTransformerModel + a per-sample Python `get_batch` loop, as the reference code's."""

    def __init__(self, ds, K: int = 20, batch_size: int = 64, scale: float = 1000.0) -> None:
        from transformers import DecisionTransformerConfig, DecisionTransformerModel
        from transformers.utils import logging

        logging.set_verbosity_error()
        self.K, self.B, self.scale = K, batch_size, scale
        self.trajs = [{"observations": ds.observations[s:s + n], "actions": ds.actions[s:s + n],
                       "rtg": ds.returns_to_go[s:s + n]}
                      for s, n in zip(ds.episode_starts, ds.episode_lengths, strict=True)]
        self.lengths = ds.episode_lengths
        self.p = self.lengths / self.lengths.sum()
        self.mean, self.std = ds.state_mean, ds.state_std + 1e-6
        self.state_dim, self.act_dim = ds.observations.shape[1], ds.actions.shape[1]
        cfg = DecisionTransformerConfig(
            state_dim=self.state_dim, act_dim=self.act_dim, hidden_size=128, max_ep_len=1000,
            n_layer=3, n_head=1, n_inner=512, activation_function="relu", resid_pdrop=0.1,
            attn_pdrop=0.1, embd_pdrop=0.1, action_tanh=True, n_positions=1024)
        self.model = DecisionTransformerModel(cfg)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=1e-4, weight_decay=1e-4)
        self.rng = np.random.default_rng(0)

    def get_batch(self):
        K, sd, ad = self.K, self.state_dim, self.act_dim
        idx = self.rng.choice(len(self.trajs), size=self.B, p=self.p)
        s, a, r, t, m = [], [], [], [], []
        for i in idx:  # one sample at a time, as the reference code does
            tr = self.trajs[i]
            si = int(self.rng.integers(0, len(tr["actions"])))
            obs = tr["observations"][si:si + K].reshape(1, -1, sd)
            n = obs.shape[1]
            s.append(np.concatenate([np.zeros((1, K - n, sd)), (obs - self.mean) / self.std], axis=1))
            a.append(np.concatenate([np.ones((1, K - n, ad)) * -10.0,
                                     tr["actions"][si:si + K].reshape(1, -1, ad)], axis=1))
            r.append(np.concatenate([np.zeros((1, K - n, 1)),
                                     tr["rtg"][si:si + K].reshape(1, -1, 1) / self.scale], axis=1))
            ts = np.minimum(np.arange(si, si + n), 999).reshape(1, -1)
            t.append(np.concatenate([np.zeros((1, K - n)), ts], axis=1))
            m.append(np.concatenate([np.zeros((1, K - n)), np.ones((1, n))], axis=1))
        f = lambda x, dt=torch.float32: torch.from_numpy(np.concatenate(x, axis=0)).to(dt)  # noqa: E731
        return f(s), f(a), f(r), f(t, torch.long), f(m)

    def model_step(self, batch) -> None:
        s, a, r, t, m = batch
        _, a_pred, _ = self.model(states=s, actions=a, rewards=None, returns_to_go=r, timesteps=t,
                                  attention_mask=m, return_dict=False)
        keep = m.reshape(-1) > 0
        loss = ((a_pred.reshape(-1, self.act_dim)[keep] - a.reshape(-1, self.act_dim)[keep]) ** 2).mean()
        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 0.25)
        self.optimizer.step()

    def step(self) -> None:
        self.model_step(self.get_batch())


@contextmanager
def _countable(model: torch.nn.Module):
    """FlopCounterMode does not see the fast path's oneDNN linear: count the plain GPT (the same
    FLOPs, `GPTConfig.fast` off) for the duration."""
    gpts = [m for m in model.modules() if is_dataclass(getattr(m, "cfg", None))
            and hasattr(m.cfg, "fast")]
    old = [m.cfg for m in gpts]
    for m in gpts:
        m.cfg = replace(m.cfg, fast=False)
    try:
        yield
    finally:
        for m, cfg in zip(gpts, old, strict=True):
            m.cfg = cfg


def _flops(fn: Callable[[], Any], ours: torch.nn.Module | None = None) -> float:
    """FLOPs that `fn` runs; through our model's fused linears too (`_countable`)."""
    from torch.utils.flop_counter import FlopCounterMode

    with _countable(ours) if ours is not None else nullcontext(), FlopCounterMode(display=False) as fc:
        fn()
    return float(fc.get_total_flops())


def bench_train_step(reps: int = 9, inner: int = 5, profiled: int = 10) -> list[Figure]:
    """The DT step in fp32 and bf16 against the pipeline peer, with its bound; the bf16 figure
    also says where its step's time goes (`step_breakdown`, over `profiled` steps), as the
    fp32 steps do in `bench_step_bounds`."""
    import step_breakdown

    ds = bench_dataset()
    peer = ReferencePipeline(ds)
    fixed = peer.get_batch()
    precisions = ("fp32", "bf16") if bf16_supported() else ("fp32",)
    ours = {p: make_trainer(gym_config("dt", **{"train.precision": p}), ds) for p in precisions}
    model_only = make_trainer(gym_config("dt"), ds)
    b = model_only.dt_sampler.sample()
    model_only.dt_sampler.sample = lambda b=b: b  # model-only: the same batch every step
    res = interleaved({"peer": peer.step, "peer_model": lambda: peer.model_step(fixed),
                        **{p: tr.step for p, tr in ours.items()}, "model_fp32": model_only.step},
                       reps, inner)
    flops = _steps_flops(ours["fp32"], 1)
    peer_flops = _peer_step_flops(peer, fixed)
    p_full = statistics.median(res["peer"])
    peak32 = matmul_peak(torch.float32)
    peak16 = matmul_peak(torch.bfloat16) if "bf16" in ours else 0.0
    figs = []
    for key, label, target in (("fp32", "train step, DT, fp32 (pipeline)", 2.5),
                               ("bf16", "train step, DT, bf16 autocast (pipeline)", 5.0)):
        if key not in ours:
            figs.append(Figure.unsupported(label, "ms/step", target, _no_bf16()))
            continue
        t = statistics.median(res[key])
        peak = peak32 if key == "fp32" else peak16
        floor = flops / (peak * 1e9)  # every FLOP of the step at the matmul peak, nothing else
        where = ""
        if key == "bf16":  # fp32's breakdowns are the step-bounds figures'
            parts = step_breakdown.breakdown(ours[key], steps=profiled, warmup=min(3, profiled))
            where = ". " + step_breakdown.describe(parts, floor * 1e3)
        figs.append(_paired(label, "ms/step", res[key], res["peer"], target,
                            f"{flops / t / 1e9:.0f} GFLOP/s = {flops / t / 1e9 / peak:.0%} of the "
                            f"{peak:.0f} GFLOP/s {key} matmul peak ({flops / 1e9:.1f} GFLOP/step; the "
                            f"peer does {peer_flops / 1e9:.1f}, {peer_flops / p_full / 1e9:.0f} GFLOP/s). "
                            f"Bound: this step's FLOPs at that peak take {floor * 1e3:.1f} ms, so no step "
                            f"doing them reaches more than {p_full / floor:.2f}x this peer here"
                            + ("; bf16 counts: tests/condt/test_fast_paths.py checks its loss curve"
                               if key == "bf16" else "") + where, scale=1e3))
    figs.append(_paired("train step, DT, fp32 (model only, fixed batch)", "ms/step", res["model_fp32"],
                        res["peer_model"], 1.0, "no target: context for the pipeline rows", scale=1e3))
    return figs


# -- every preset and phase against its own bound -------------------------------------------------
STEP_BOUND_TARGET = 0.8  # the step at >= 80 % of its bound (its FLOPs at the matmul peak)
PRESET_STEPS = (("dt", "paper", "main"), ("dt", "reference", "main"),
                ("condt", "paper", "pretrain"), ("condt", "paper", "main"),
                ("condt", "reference", "pretrain"), ("condt", "reference", "main"))


def preset_trainer(variant: str, fidelity: str, phase: str, ds, precision: str = "fp32"):
    """A Trainer of `variant` under the `fidelity` preset (its own pre-training length, losses,
    embeddings and cadence), in `precision`, at the first step of `phase` ("pretrain" or "main")."""
    cfg = RunConfig(variant=variant, dataset="hopper-medium", fidelity=fidelity).with_overrides(
        {"eval.episodes": 0, "eval.export_embeddings": False, "train.log_every": 10_000,
         "train.precision": precision})
    tr = make_trainer(cfg, ds)
    pre = tr.cfg.train.pretrain_steps
    if phase == "pretrain" and not pre:
        raise ValueError(f"{variant} under the {fidelity} preset has no pre-training phase")
    tr.jump_to(0 if phase == "pretrain" else pre)
    return tr


def _steps_flops(trainer, steps: int) -> float:
    """The matmul FLOPs of the trainer's next `steps` steps (whole steps: the contrastive loss,
    the DT loss, their backward), per step."""
    flops = _flops(lambda: [trainer.step() for _ in range(steps)], trainer.model)
    return flops / steps


def bench_step_bounds(reps: int = 9, inner: int = 5, profiled: int = 10) -> list[Figure]:
    """Each preset's and phase's fp32 step (`PRESET_STEPS`) as a fraction of its bound: its
    FLOPs at the matmul peak, the peak measured in the same repetitions (the faster of ATen's
    `mm` and oneDNN's linear on 1024 x 1024, timed between the steps). Every figure also says
    where the step's time goes (`step_breakdown`, over `profiled` steps), so a step short of
    80 % shows why."""
    import step_breakdown

    ds = bench_dataset()
    trainers = {key: preset_trainer(*key, ds) for key in PRESET_STEPS}
    flops = {key: _steps_flops(tr, 4) for key, tr in trainers.items()}
    for key, tr in trainers.items():  # back to the phase's first step after the counting
        tr.jump_to(0 if key[2] == "pretrain" else tr.cfg.train.pretrain_steps)
    n = 1024
    res = interleaved({**peak_candidates(torch.float32, n),
                       **{key: tr.step for key, tr in trainers.items()}}, reps, inner)
    peaks = [2 * n ** 3 / min(x, y) for x, y in zip(res["mm"], res["linear"], strict=True)]
    figs = []
    for key, tr in trainers.items():
        variant, fidelity, phase = key
        bounds = [flops[key] / peak for peak in peaks]  # seconds: every FLOP at that repetition's peak
        floor = flops[key] / statistics.median(peaks)
        parts = step_breakdown.breakdown(tr, steps=profiled, warmup=min(3, profiled))
        figs.append(_paired(
            f"train step at its bound, {variant}, {fidelity} preset, {phase} phase (fp32)", "ms/step",
            res[key], bounds, STEP_BOUND_TARGET,
            f"the ratio is the bound over the step: {flops[key] / 1e9:.2f} GFLOP/step at the "
            f"{statistics.median(peaks) / 1e9:.0f} GFLOP/s matmul peak take {floor * 1e3:.1f} ms. "
            + step_breakdown.describe(parts, floor * 1e3), scale=1e3))
    return figs


def _no_bf16() -> str:
    info = cpu_info()
    return (f"{info['model']} ({info['isa']}) has "
            + ("no native bf16" if info["fused_linear"].get("bfloat16") else "no oneDNN bf16 linear")
            + ": bf16 trains there on fp32 GEMMs or the plain path, slower than fp32")


def _peer_step_flops(peer: ReferencePipeline, batch) -> float:
    return _flops(lambda: peer.model_step(batch))


def bench_overhead(reps: int = 9, inner: int = 5) -> list[Figure]:
    """ConDT parallel-mode step vs DT step (target <= 1.10, paper 1.23), and the pre-training
    mode's total cost over a paper-length run (100k pre-train + 100k main steps) vs the paper's 1.38."""
    ds = bench_dataset()
    dt = make_trainer(gym_config("dt"), ds)
    condt = make_trainer(gym_config("condt"), ds)
    pre = make_trainer(gym_config("condt", **{"train.pretrain_steps": 10 ** 9}), ds)
    # pre-training mode: pretrain steps (contrastive only) + main steps with beta_after_pretrain=0
    main_after = make_trainer(gym_config("condt", **{"train.beta": 0.0}), ds)
    res = interleaved({"dt": dt.step, "condt": condt.step, "pre": pre.step,
                        "main": main_after.step}, reps, inner)
    t_pre, t_main = statistics.median(res["pre"]), statistics.median(res["main"])
    # the pre-training mode's total per repetition: 100k pre-train + 100k main steps, vs 100k DT
    total_pre = [100_000 * (a + b) for a, b in zip(res["pre"], res["main"], strict=True)]
    total_dt = [100_000 * x for x in res["dt"]]
    return [
        _paired("ConDT overhead, parallel mode (DT time / ConDT time)", "ms/step", res["condt"],
                res["dt"], round(1 / 1.10, 3), "paper: ConDT costs 1.23x DT (Table 7)", scale=1e3),
        _paired("ConDT overhead, pre-training mode (DT time / ConDT time)", "s per 100k+100k steps",
                total_pre, total_dt, round(1 / 1.38, 3), (
                    f"pre-train step {t_pre * 1e3:.1f} ms, main step {t_main * 1e3:.1f} ms; the paper's"
                    " pre-trained ConDT costs 1.38x DT; target here: no worse than the paper")),
    ]


def _eval_model(ds):
    tr = make_trainer(gym_config("dt", **{"train.steps": 200, "train.warmup_steps": 20}), ds)
    for _ in range(200):
        tr.step()
    return tr


def bench_eval(episodes: int = 100, max_steps: int = 100, reps: int = 5) -> list[Figure]:
    """100 Hopper episodes batched (with the evaluation's caches) vs one at a time (recomputing
    every window), same model and seeds. Hopper's unhealthy termination is off so every episode
    runs `max_steps` steps in both modes (same work). The repetitions alternate (ours, peer,
    ours, ...) so a slow spell of the machine hits both. The limit is that of an evaluation that
    recomputes every window: physics + the full forwards' FLOPs at the fp32 matmul peak, both
    measured in each repetition right after ours (this host's speed drifts by more than the
    1.1x the figure allows within minutes: docs/performance.md), so ours is judged against the
    limit of its own moment. Ours takes the evaluation's default lanes (one forked process per
    thread, each with its share of the episodes); a context row prints one group on all threads
    beside it."""
    from condt.eval_lanes import lane_count
    from condt.evaluate import evaluate

    ds = bench_dataset()
    tr = _eval_model(ds)
    spec = replace(tr.spec, env_kwargs={"terminate_when_unhealthy": False})
    inputs = _policy_inputs(tr)
    # ours: batched, with the caches; the peer: one episode at a time, every window recomputed
    # (context: batched without the caches)
    run = lambda batched, min_rows, cache, lanes="auto": evaluate(  # noqa: E731
        tr.model, spec, inputs, episodes, 3600.0, batched=batched, max_steps=max_steps,
        min_rows=min_rows, cache=cache, lanes=lanes).seconds
    run(True, 32, True)  # warm-up
    lanes = lane_count("auto", episodes, 32)
    flops = _eval_forward_flops(tr, episodes) * max_steps
    ours, peer, uncached, one_group, physics, peaks = [], [], [], [], [], []
    for _ in range(reps):
        ours.append(run(True, 32, True))
        physics.append(_physics_seconds(spec, episodes * max_steps))
        peaks.append(peak_now(torch.float32))
        peer.append(run(False, 1, False))
        uncached.append(run(True, 32, False))
        if lanes > 1:
            one_group.append(run(True, 32, True, 1))
    limits = [ph + flops / (pk * 1e9) for ph, pk in zip(physics, peaks, strict=True)]
    ratios = tuple(o / lim for o, lim in zip(ours, limits, strict=True))
    limit, phys, peak = (statistics.median(x) for x in (limits, physics, peaks))
    return [_paired(f"evaluation, {episodes} Hopper episodes x {max_steps} steps (batched vs one at a time)",
                    "s", ours, peer, 8.0,
                    f"limit {limit:.2f} s (median of the repetitions') = physics {phys:.2f} s + "
                    f"{flops / 1e9:.0f} GFLOP of recomputing forwards at the {peak:.0f} GFLOP/s fp32 "
                    f"peak (the repetitions' peaks {min(peaks):.0f}-{max(peaks):.0f}); batched is "
                    f"{statistics.median(ratios):.2f}x the limit of its repetition (median)",
                    limit=limit, limit_factor=1.1, limit_ratios=ratios),
            _paired("evaluation, the same batched with the caches vs without", "s", ours, uncached, 1.0,
                    "no target: context (what the token and first-block caches save)")] + ([
            _paired(f"evaluation, the same in {lanes} lanes vs in one group on "
                    f"{torch.get_num_threads()} threads", "s", ours, one_group, 1.0,
                    "no target: context (what the lanes' processes save: one core's physics beside "
                    "the other's forward)")] if one_group else [])


def _eval_forward_flops(tr, rows: int) -> float:
    """FLOPs of one full-window (K steps) batched evaluation forward."""
    m, K = tr.model, tr.cfg.model.context_length
    s = torch.zeros(rows, K, *m.state_shape)
    a = torch.zeros(rows, K, dtype=torch.long) if m.discrete else torch.zeros(rows, K, m.act_dim)
    g, t = torch.zeros(rows, K), torch.zeros(rows, K, dtype=torch.long)
    was = m.training
    m.eval()
    with torch.inference_mode():
        flops = _flops(lambda: m(s, a, g, t, last_only=True), m)
    m.train(was)
    return flops


def _policy_inputs(tr):
    from condt.evaluate import PolicyInputs

    m, t = tr.cfg.model, tr.cfg.train
    return PolicyInputs(tr.ds.state_mean, tr.ds.state_std, t.state_norm_eps, t.rtg_scale,
                        m.context_length, m.max_ep_len)


def _physics_seconds(spec, steps: int) -> float:
    from condt.envs import make_env

    env = make_env(spec, max_episode_steps=steps + 1)
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(a)
    env.close()
    return time.perf_counter() - t0


def _sweep_trial(args: tuple[str, int, int, int, int]) -> float:
    """One whole trial in a worker process: data, model, training, a final evaluation."""
    variant, seed, steps, episodes, threads = args
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    cfg = gym_config(variant, **{"seed": seed, "train.steps": steps, "train.warmup_steps": 10,
                                 "eval.episodes": episodes, "eval.max_steps": 100})
    make_trainer(cfg, bench_dataset()).run()
    return time.perf_counter() - t0


def bench_sweep(steps: int = 25, episodes: int = 8, reps: int = 5) -> list[Figure]:
    """A sweep of four trials (DT and ConDT x 2 seeds, each `steps` gym-config steps and a final
    evaluation of `episodes` Hopper episodes) on this machine's 2 CPUs, in wall seconds per
    sweep. Trials are handed to whichever worker is free, as the service's queue does.

    * target: 2 trials at once, each pinned to 1 thread (as the Ray workers pin them), vs the
      same trials one after the other with the same resources: the sweep's scaling.
    * context: the serial sweep giving each trial both cores (torch's default), and 2 trials at
      once left unpinned (each with 2 threads on 2 cores: oversubscribed).
    Modes alternate within each repetition so a slow spell of the machine hits all of them."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    grid = lambda threads: [(v, seed, steps, episodes, threads)  # noqa: E731
                            for seed in (0, 1) for v in ("dt", "condt")]
    times: dict[str, list[float]] = {"concurrent": [], "serial": [], "serial_2t": [], "unpinned": []}
    with ctx.Pool(2) as two, ctx.Pool(1) as one:
        two.map(_sweep_trial, [("dt", 0, 2, 1, 1)] * 2, chunksize=1)  # warm the workers (imports)
        one.map(_sweep_trial, [("dt", 0, 2, 1, 1)])
        # mode: (pool, threads per trial, repetitions); the context rows take 3, and the slow
        # unpinned mode one
        modes = {"concurrent": (two, 1, reps), "serial": (one, 1, reps), "serial_2t": (one, 2, 3),
                 "unpinned": (two, 2, 1)}
        for r in range(reps):
            for mode, (pool, threads, n) in modes.items():
                if r >= n:
                    continue
                t0 = time.perf_counter()
                pool.map(_sweep_trial, grid(threads), chunksize=1)
                times[mode].append(time.perf_counter() - t0)
    what = f"DT and ConDT x 2 seeds, trials of {steps} steps and {episodes} evaluation episodes"
    conc = times["concurrent"]
    return [
        _paired("sweep scaling, 2 trials at once vs one after the other (1 thread each)",
                "s per sweep", conc, times["serial"], 1.9, what),
        # the context rows ran fewer repetitions: paired with the first concurrent ones
        _paired("sweep, 2 trials at once (1 thread each) vs serial with both cores per trial",
                "s per sweep", conc[: len(times["serial_2t"])], times["serial_2t"], 1.0,
                "no target: context (what running trials one by one with torch's default threads gives)"),
        _paired("sweep, pinned (1 thread each) vs unpinned (2 threads each) concurrent trials",
                "s per sweep", conc[: len(times["unpinned"])], times["unpinned"], 1.0,
                "no target: context (why the workers pin threads)"),
    ]


def bench_atari_eval(episodes: int = 4, max_steps: int = 100, reps: int = 3) -> list[Figure]:
    """Breakout evaluation with the frame-embedding cache vs recomputing the Nature CNN over every
    window (`evaluate(cache=False)`), same model and seeds, in seconds per evaluation. The model
    is `benchmarks/atari_eval_memory.py`'s (the Atari DT shrunk to h 64, 2 layers, K 30, trained a
    few steps on a generated Breakout set); both sides must play the same episodes."""
    import os
    import tempfile

    try:
        import ale_py  # noqa: F401
    except ImportError:
        return [Figure.unsupported("Atari evaluation", "s", 4.0,
                                   "the `atari` extra (ale-py) is not installed")]
    from condt.evaluate import PolicyInputs, evaluate

    old_home = os.environ.get("CONDT_HOME")
    with tempfile.TemporaryDirectory(prefix="condt-bench-atari-") as home:
        os.environ["CONDT_HOME"] = home  # the generated set lives only for this figure
        try:
            from condt.data.generators import generate

            ds = generate("breakout", transitions=3000, seed=0, progress=False)
            tr = make_trainer(RunConfig(variant="dt", dataset="breakout").with_overrides({
                "model.embed_dim": 64, "model.n_layer": 2, "model.n_head": 4, "train.steps": 20,
                "train.batch_size": 8, "eval.episodes": 0, "eval.every": 0}), ds)
            for _ in range(20):
                tr.step()
        finally:
            if old_home is None:
                os.environ.pop("CONDT_HOME", None)
            else:
                os.environ["CONDT_HOME"] = old_home
    m, t = tr.cfg.model, tr.cfg.train
    inputs = PolicyInputs(ds.state_mean, ds.state_std, t.state_norm_eps, t.rtg_scale, m.context_length,
                          m.max_ep_len, frames=True)
    results = {}

    def run(cache: bool) -> float:
        res = evaluate(tr.model, tr.spec, inputs, episodes, tr.cfg.eval.target_return, seed=1,
                       deterministic=False, max_steps=max_steps, cache=cache)
        results[cache] = (res.returns.tolist(), res.lengths.tolist())
        return res.seconds

    ours, peer = [], []
    for _ in range(reps):
        ours.append(run(True))
        peer.append(run(False))
    same = results[True] == results[False]
    fig = _paired(f"Atari evaluation, {episodes} Breakout episodes x {max_steps} steps (CNN cached vs not)",
                  "s", ours, peer, 4.0,
                  f"K {m.context_length}; the frame-embedding cache vs the Nature CNN over every window; "
                  + ("the same episodes both ways" if same else
                     f"DIFFERENT episodes (a fault, so it fails): cached {results[True]}, "
                     f"recomputing {results[False]}"))
    if not same:
        fig.ratio = 0.0
    return [fig]


BENCHES = {"train-step": bench_train_step, "step-bounds": bench_step_bounds,
           "overhead": bench_overhead, "eval": bench_eval,
           "sweep": bench_sweep, "atari-eval": bench_atari_eval}


def run(which: str, reps: int | None = None) -> list[Figure]:
    """`reps` None: each bench's own default (9 short repetitions for the train steps, whose
    blocks of 5 steps alternate quickly enough that a slow spell of the machine hits ours and
    the peer alike; 5 for evaluation and the sweep, whose repetitions take seconds; 3 for the
    Atari evaluation, whose recomputing peer takes tens of seconds)."""
    names = list(BENCHES) if which == "all" else [which]
    figs: list[Figure] = []
    for name in names:
        fn = BENCHES[name]
        figs += fn() if reps is None else fn(reps=reps)
    return figs


def format_table(figs: list[Figure]) -> str:
    """One row per figure (medians, the ratio, the target, met or not), then its CPU, the min /
    median / max of ours, the peer and the per-repetition ratios, the target in words and the note."""
    lines = [f"{'figure':<72}{'ours':>10}{'peer':>10}{'ratio':>8}{'target':>8}  met",
             "-" * 112]
    for f in figs:
        where = f"    on {f.cpu}" if f.cpu else ""
        if not f.supported:
            lines.append(f"{f.name:<72}{'not supported on this CPU':>36}  -")
            lines += [x for x in (where, f"    target {f.target_text()}; {f.note}") if x]
            continue
        lines.append(f"{f.name:<72}{f.ours:>10.2f}{f.peer:>10.2f}{f.ratio:>8.2f}{f.target:>8.2f}  "
                     f"{'yes' if f.passed else 'NO'}")
        if where:
            lines.append(where)
        lines.append(f"    {f.unit}, min / median / max: ours {f.ours_range[0]:.2f} / {f.ours:.2f} / "
                     f"{f.ours_range[1]:.2f}, peer {f.peer_range[0]:.2f} / {f.peer:.2f} / "
                     f"{f.peer_range[1]:.2f}, ratio {f.ratio_range[0]:.2f} / {f.ratio_median:.2f} / "
                     f"{f.ratio_range[1]:.2f}")
        lines.append(f"    target {f.target_text()}: {'met' if f.passed else 'NOT met'}. {f.note}")
    return "\n".join(lines)


def report(which: str, as_json: bool = False, reps: int | None = None, steady_s: float = 10.0) -> int:
    """Run the figures of `which` (a name in BENCHES, or "all") and print them, with how steady
    the host's speed was before and after them (`common.host_steadiness`, `steady_s` each)."""
    from condt.models.fast import kernels

    on = kernels.available()  # built before any timing starts
    before = host_steadiness(steady_s)
    figs = run(which, reps=reps)
    after = host_steadiness(steady_s)
    where = cpu_short()
    for f in figs:
        f.cpu = where
    if as_json:
        print(json.dumps({"threads": torch.get_num_threads(), "torch": torch.__version__,
                          "cpu_kernels": on, "cpu": cpu_info(), "host_steadiness": {
                              "before": before, "after": after}, "figures": [f.row() for f in figs]},
                         indent=2))
    else:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, fused CPU kernels "
              f"{'on' if on else 'off (PyTorch path)'}")
        print(cpu_header())
        print(steadiness_line(before, "before the figures"))
        print(steadiness_line(after, "after them"))
        print(format_table(figs))
    return 0


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="benchmarks/figures.py",
        description="speed figures as ratios against a peer measured in the same run")
    parser.add_argument("which", choices=[*BENCHES, "all"])
    parser.add_argument("--reps", type=_positive, default=None,
                        help="repetitions (median, min, max reported); default 9 for the "
                             "train-step figures, 5 for evaluation and the sweep, 3 for the "
                             "Atari evaluation")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--steady-s", type=_positive, default=10, metavar="S",
                        help="seconds of the host-steadiness samples before and after the figures "
                             "(default 10)")
    add_fast_path_overrides(parser)
    args = parser.parse_args(argv)
    apply_fast_path_overrides(args)
    return report(args.which, args.json, args.reps, args.steady_s)


if __name__ == "__main__":
    sys.exit(main())
