"""bf16 on a CPU without native bf16: the gym config's DT step in fp32, in bf16 as the fast path
runs it, and in bf16 on PyTorch's own path (`capability.FAST_BF16_LINEAR` off for its steps), taking
turns in one process (blocks of `--inner` steps, `--reps` repetitions; min / median / max per step).

Where the CPU has no native bf16 and oneDNN no bf16 linear (an AVX2-only x86 CPU), the fast path
takes bf16's products as fp32 GEMMs on bf16-rounded operands (`condt.models.fast.linear`,
`linear_kernel` "fp32_compute"); PyTorch's own bf16 GEMMs there are a slow fallback. Elsewhere
both bf16 rows run native bf16 kernels, and the comparison is the fused linear against F.linear.

    .venv/bin/python benchmarks/bf16_without_native.py [--reps 7] [--inner 5]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics

import figures
import torch
from common import cpu_header, interleaved

from condt.models.fast import capability


def _with_bf16_linear(on: bool) -> None:
    """The fast path's fused bf16 linear on or off, the probe redone (its once-per-process notice
    on stderr is dropped: it would print at every reset)."""
    capability.FAST_BF16_LINEAR = on
    capability.reset()
    with contextlib.redirect_stderr(io.StringIO()):
        capability.fused_linear(torch.bfloat16)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=figures._positive, default=7)
    ap.add_argument("--inner", type=figures._positive, default=5)
    args = ap.parse_args(argv)
    print(cpu_header())
    ds = figures.bench_dataset()
    trainers = {p: figures.make_trainer(figures.gym_config("dt", **{"train.precision": p}), ds)
                for p in ("fp32", "bf16")}
    kernel = capability.probe().facts("bf16")["linear_kernel"]
    plain = figures.make_trainer(figures.gym_config("dt", **{"train.precision": "bf16"}), ds)

    def plain_step():  # PyTorch's bf16 path for this step only (its row carries the two
        _with_bf16_linear(False)  # re-probes), the probe back as it was after
        try:
            plain.step()
        finally:
            _with_bf16_linear(True)

    times = interleaved({"fp32": trainers["fp32"].step, f"bf16 ({kernel})": trainers["bf16"].step,
                         "bf16 (plain, FAST_BF16_LINEAR off)": plain_step},
                        reps=args.reps, inner=args.inner, warmup=2)
    medians = {k: statistics.median(v) for k, v in times.items()}
    for name, v in times.items():
        print(f"  {name}: {min(v) * 1e3:.1f} / {medians[name] * 1e3:.1f} / {max(v) * 1e3:.1f} ms/step "
              f"(min / median / max), {medians[name] / medians['fp32']:.2f}x fp32")
    fast, slow = (medians[k] for k in list(times)[1:])
    print(f"  bf16: the fast path {slow / fast:.2f}x faster than PyTorch's own")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
