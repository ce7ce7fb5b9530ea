"""Where one train step's time goes, by kind of work: torch.profiler over a few steps of a
`condt.train.Trainer`, each op's own time put in one of

* **GEMMs**: ATen's `mm`/`addmm`/`bmm`/`baddbmm`, oneDNN's linear (`mkldnn::_linear_pointwise`)
  and backward-weights primitive (`aten::mkldnn_linear_backward_weights`: the fp32 weight
  gradient where `capability.onednn_weight_grad` is on; the conversions of its operands,
  `aten::to_mkldnn` / `to_dense`, are other ops) and the fused causal-attention kernel (its
  work is two batched products and a softmax);
* **fused kernels**: the project's other C++ kernels (`condt_cpu::*`: dropout, add+dropout+
  LayerNorm, ReLU-gradient+bias) and their backwards;
* **other ops**: every other tensor op (LayerNorm, softmax, copies, concatenations, sums, ...);
* **optimizer**: AdamW's `step` and `zero_grad` and the gradient clipping, with their ops;
* **sampling**: the batch samplers, with their ops;
* **Python and autograd**: the time in no op (the model's Python, autograd's engine and custom
  functions' wrappers, and the profiler's own bookkeeping).

The profiler's wall time is longer than an unprofiled step's: the shares are what to read.

    .venv/bin/python benchmarks/step_breakdown.py [--variant condt] [--fidelity paper|reference]
        [--phase main|pretrain] [--precision fp32|bf16] [--steps 10]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from contextlib import contextmanager
from typing import Any, Callable

import torch
from common import interleaved
from torch.autograd.profiler import record_function

GEMMS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::addbmm",
         "aten::_addmm_activation", "mkldnn::_linear_pointwise", "aten::mkldnn_linear",
         "aten::mkldnn_linear_backward_weights", "condt_cpu::causal_attention"}
SAMPLING, CLIP = "bench::sampling", "bench::clip_grad_norm"
CATEGORIES = ("GEMMs", "fused kernels", "other ops", "optimizer", "sampling", "Python and autograd")


def _category(event: Any) -> str:
    """The category of `event`'s own time (`CATEGORIES`), from its name and its ancestors'."""
    e = event
    while e is not None:
        if e.name == SAMPLING:
            return "sampling"
        if e.name == CLIP or e.name.startswith("Optimizer."):
            return "optimizer"
        e = e.cpu_parent
    name = event.name
    if name in GEMMS:
        return "GEMMs"
    if name.startswith("condt_cpu::"):
        return "fused kernels"
    if name.startswith(("aten::", "mkldnn::", "prim::")):
        return "other ops"
    return "Python and autograd"  # annotations, autograd nodes, custom Functions' Python


@contextmanager
def _labelled(trainer) -> Any:
    """The trainer's samplers and `clip_grad_norm_` inside profiler labels, for the duration."""
    wrapped: list[tuple[Any, Callable]] = []
    for sampler in (trainer.dt_sampler, getattr(trainer, "con_sampler", None)):
        if sampler is None:
            continue
        original = sampler.sample

        def sample(original=original):
            with record_function(SAMPLING):
                return original()

        sampler.sample = sample
        wrapped.append((sampler, original))
    clip = torch.nn.utils.clip_grad_norm_

    def clip_labelled(*args: Any, **kwargs: Any):
        with record_function(CLIP):
            return clip(*args, **kwargs)

    torch.nn.utils.clip_grad_norm_ = clip_labelled
    try:
        yield
    finally:
        torch.nn.utils.clip_grad_norm_ = clip
        for sampler, original in wrapped:
            sampler.sample = original


def breakdown(trainer, steps: int = 10, warmup: int = 3,
              gemm_calls: dict | None = None) -> dict[str, float]:
    """Milliseconds per step in each of `CATEGORIES` over `steps` profiled steps of `trainer`
    (its next ones: the phase its step count is in), "wall" (the profiled step's) and
    "GEMMs alone" (the same GEMM calls, each timed by itself with contiguous inputs of its
    shapes: what those shapes cost on this CPU outside the step)."""
    from torch.profiler import ProfilerActivity, profile

    with _labelled(trainer):
        for _ in range(warmup):
            trainer.step()
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            t0 = time.perf_counter()
            for _ in range(steps):
                trainer.step()
            wall = time.perf_counter() - t0
    out = dict.fromkeys(CATEGORIES, 0.0)
    calls: dict[tuple[str, str], list] = {}  # (op, its inputs' repr) -> [count, ms in the step, inputs]
    for event in prof.events():
        category = _category(event)
        out[category] += event.self_cpu_time_total / 1e3  # us -> ms
        if category == "GEMMs":
            inputs = (event.input_shapes, list(event.concrete_inputs or []),
                      list(getattr(event, "input_dtypes", None) or []))
            call = calls.setdefault((event.name, repr(inputs)), [0, 0.0, inputs])
            call[0] += 1
            call[1] += event.self_cpu_time_total / 1e3
    out["Python and autograd"] += max(0.0, wall * 1e3 - sum(out.values()))  # in no op at all
    alone = {key: n * _alone_ms(key[0], *inputs) for key, (n, _, inputs) in calls.items()}
    if gemm_calls is not None:  # per call kind: (shapes, calls, ms in the step, ms alone), per step
        gemm_calls.update({key: (inputs[0], n / steps, ms / steps, alone[key] / steps)
                           for key, (n, ms, inputs) in calls.items()})
    return {**{k: v / steps for k, v in out.items()}, "wall": wall * 1e3 / steps,
            "GEMMs alone": sum(alone.values()) / steps}


# the profiler's names of the dtypes a replayed GEMM may take (anything else: float32)
_DTYPES = {"float": torch.float32, "c10::BFloat16": torch.bfloat16, "c10::Half": torch.float16,
           "double": torch.float64}


def replay_inputs(shapes: list, dtypes: list | None = None) -> list[torch.Tensor | None]:
    """Random contiguous tensors of the profiler's `shapes` in its `dtypes` (None for a
    non-tensor argument, float32 where the dtype is missing or not one of `_DTYPES`)."""
    dtypes = list(dtypes or []) + [""] * (len(shapes) - len(dtypes or []))
    return [torch.randn(s, dtype=_DTYPES.get(d, torch.float32)) if s else None
            for s, d in zip(shapes, dtypes, strict=False)]


def _alone_ms(name: str, shapes: list, concrete: list, dtypes: list | None = None, reps: int = 5,
              inner: int = 5) -> float:
    """One GEMM call of `name` on random contiguous inputs of `shapes` in the profiler's
    `dtypes` (a bf16 step's products in bf16), and the scalars in `concrete`, by itself:
    milliseconds per call, the median of `reps` blocks of `inner`."""
    t = replay_inputs(shapes, dtypes)
    c = concrete + [None] * (len(shapes) - len(concrete))
    ops = {
        "aten::mm": lambda: torch.mm(t[0], t[1]),
        "aten::bmm": lambda: torch.bmm(t[0], t[1]),
        "aten::addmm": lambda: torch.addmm(t[0], t[1], t[2], beta=c[3] or 1, alpha=c[4] or 1),
        "aten::baddbmm": lambda: torch.baddbmm(t[0], t[1], t[2], beta=c[3] or 1, alpha=c[4] or 1),
        "aten::addbmm": lambda: torch.addbmm(t[0], t[1], t[2]),
        "mkldnn::_linear_pointwise":
            lambda: torch.ops.mkldnn._linear_pointwise(t[0], t[1], t[2], "none", [], ""),
        "condt_cpu::causal_attention":
            lambda: torch.ops.condt_cpu.causal_attention(t[0], t[1], t[2], c[3] or 0),
    }
    if name == "aten::mkldnn_linear_backward_weights":  # g and x converted beforehand, w dense
        m = [t[0].to_mkldnn(), t[1].to_mkldnn(), t[2]]  # as `capability.onednn_backward_weights`
        ops[name] = lambda: torch.ops.aten.mkldnn_linear_backward_weights(*m, bool(c[3]))
    fn = ops.get(name)
    if fn is None:  # a GEMM op without a replay here: counted as it ran in the step
        return 0.0
    return statistics.median(interleaved({name: fn}, reps, inner)[name]) * 1e3


def describe(parts: dict[str, float], floor_ms: float) -> str:
    """`breakdown`'s result in words; `floor_ms`: the step's FLOPs at the matmul peak."""
    wall, gemm, alone = parts["wall"], parts["GEMMs"], parts["GEMMs alone"]
    shares = ", ".join(f"{k} {parts[k]:.2f} ms ({parts[k] / wall:.0%})" for k in CATEGORIES)
    text = f"Profiled step {wall:.2f} ms: {shares}."
    if gemm > 0 and alone > 0:
        text += (f" Its GEMMs run at {floor_ms / gemm:.0%} of the peak in the step; the same calls "
                 f"alone take {alone:.2f} ms ({floor_ms / alone:.0%} of the peak at these shapes), "
                 f"so a step of nothing but them would be at {floor_ms / alone:.0%} of its bound")
    return text


def main(argv: list[str] | None = None) -> int:
    import figures
    from common import cpu_header

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="condt",
                    choices=["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"])
    ap.add_argument("--fidelity", default="paper", choices=["paper", "reference"])
    ap.add_argument("--phase", default="main", choices=["main", "pretrain"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--steps", type=figures._positive, default=10)
    args = ap.parse_args(argv)
    print(cpu_header())
    trainer = figures.preset_trainer(args.variant, args.fidelity, args.phase, figures.bench_dataset(),
                                     precision=args.precision)
    calls: dict = {}
    parts = breakdown(trainer, args.steps, gemm_calls=calls)
    for k in (*CATEGORIES, "wall", "GEMMs alone"):
        print(f"{k:<22}{parts[k]:>9.2f} ms")
    print("\nGEMM calls per step, by how much longer they take in the step than alone:")
    print(f"{'op':<30}{'shapes':<48}{'calls':>6}{'in step':>10}{'alone':>10}")
    for (name, _), (shapes, n, ms, alone) in sorted(calls.items(), key=lambda kv: kv[1][3] - kv[1][2]):
        print(f"{name:<30}{str(shapes)[:47]:<48}{n:>6.0f}{ms:>8.2f}ms{alone:>8.2f}ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
