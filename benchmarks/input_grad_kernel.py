"""The fp32 linear's input gradient g·W: ATen's `mm` (MKL) against oneDNN's linear with Wᵀ.

First the backward's products alone, per shape of the gym config's step (3,776 rows: B 64 x 59
tokens), then the whole fp32 DT step of `benchmarks/figures.py train-step` with
`CONDT_ONEDNN_INPUT_GRAD` set to 0 and 1 in turn (blocks of 5 steps, alternating, one process).
The ratio is ATen's time over oneDNN's: above 1, oneDNN is the faster (the default on AMD CPUs).

    .venv/bin/python benchmarks/input_grad_kernel.py [--pairs 21]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import figures
import torch
from common import cpu_header

from condt.models.fast import capability

ROWS = 3776
# (in, out): c_attn, attention's c_proj, c_fc, the MLP's c_proj
SHAPES = ((128, 384), (128, 128), (128, 512), (512, 128))


def _ms(fn, reps: int = 15, inner: int = 10) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner * 1e3)
    return statistics.median(times)


def products() -> None:
    op = torch.ops.mkldnn._linear_pointwise
    for k, n in SHAPES:
        g, w = torch.randn(ROWS, n), torch.randn(n, k)
        wt = w.t().contiguous()
        aten = _ms(lambda g=g, w=w: g @ w)
        onednn = _ms(lambda g=g, wt=wt: op(g, wt, None, "none", [], ""))
        print(f"  g.W for {k}->{n}: ATen mm {aten:.2f} ms, oneDNN {onednn:.2f} ms ({aten / onednn:.2f}x)")


def whole_step(pairs: int) -> None:
    tr = figures.make_trainer(figures.gym_config("dt"), figures.bench_dataset())

    def block(choice: str) -> float:
        os.environ[capability.ENV_ONEDNN_INPUT_GRAD] = choice
        capability.reset()
        t0 = time.perf_counter()
        for _ in range(5):
            tr.step()
        return (time.perf_counter() - t0) / 5 * 1e3

    for _ in range(2):
        block("0"), block("1")
    res: dict[str, list[float]] = {"0": [], "1": []}
    for i in range(pairs):
        for choice in ("0", "1") if i % 2 == 0 else ("1", "0"):
            res[choice].append(block(choice))
    ratios = sorted(a / b for a, b in zip(res["0"], res["1"], strict=True))
    aten, onednn = statistics.median(res["0"]), statistics.median(res["1"])
    spread = " / ".join(f"{r:.2f}" for r in (ratios[0], statistics.median(ratios), ratios[-1]))
    print(f"  fp32 DT step: ATen mm {aten:.1f} ms, oneDNN {onednn:.1f} ms, {aten / onednn:.3f}x "
          f"(per pair min / median / max {spread})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=figures._positive, default=21)
    args = ap.parse_args()
    print(cpu_header())
    if not capability.probe().fused_linear["float32"]:
        print("no oneDNN fp32 linear on this CPU: nothing to compare")
        return 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    products()
    whole_step(args.pairs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
