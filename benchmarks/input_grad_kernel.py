"""The fp32 linear's input gradient g·W: ATen's `mm` (MKL) against oneDNN's linear with Wᵀ.

First the backward's products alone, per shape of the gym config's step (3,776 rows: B 64 x 59
tokens), then the whole fp32 DT step of `benchmarks/figures.py train-step` with
`capability.ONEDNN_INPUT_GRAD` off and on in turn (blocks of 5 steps, taking turns, one process).
The ratio is ATen's time over oneDNN's: above 1, oneDNN is the faster (the default on AMD CPUs
with AVX-512). The weight gradient gᵀ·x is timed the same way, per shape, with the copies oneDNN's
linear needs, and with oneDNN's backward-weights primitive (`weight_grads`); then the whole step
with `capability.ONEDNN_WEIGHT_GRAD` off and on, the same way. Where the CPU has native bf16, the
bf16 step's weight gradient too, against the other ways to compute it (`bf16_weight_grads`).

    .venv/bin/python benchmarks/input_grad_kernel.py [--pairs 21]
"""

from __future__ import annotations

import argparse
import statistics

import figures
import torch
from common import bf16_supported, cpu_header, interleaved

from condt.models.fast import capability

ROWS = 3776
# (in, out): c_attn, attention's c_proj, c_fc, the MLP's c_proj
SHAPES = ((128, 384), (128, 128), (128, 512), (512, 128))


def products() -> None:
    op = torch.ops.mkldnn._linear_pointwise
    for k, n in SHAPES:
        g, w = torch.randn(ROWS, n), torch.randn(n, k)
        wt = w.t().contiguous()
        res = interleaved({"aten": lambda g=g, w=w: g @ w,
                           "onednn": lambda g=g, wt=wt: op(g, wt, None, "none", [], "")}, 15, 10)
        aten, onednn = (statistics.median(res[key]) * 1e3 for key in ("aten", "onednn"))
        print(f"  g.W for {k}->{n}: ATen mm {aten:.2f} ms, oneDNN {onednn:.2f} ms ({aten / onednn:.2f}x)")


def weight_grads() -> None:
    """The weight gradient gᵀ·x, which stays on ATen's `mm` (MKL): against oneDNN's linear,
    which needs gᵀ and xᵀ as contiguous copies (its operands are row-major), and against oneDNN's
    backward-weights primitive (`aten::mkldnn_linear_backward_weights`, with the bias gradient),
    which takes only MKLDNN-layout tensors: timed on tensors converted beforehand (what it costs
    where the activations already lived in that layout) and converting g and x in each call (what
    a dense step would pay). GFLOP/s beside each time."""
    op = torch.ops.mkldnn._linear_pointwise
    bw = torch.ops.aten.mkldnn_linear_backward_weights
    for k, n in SHAPES:
        g, x, w = torch.randn(ROWS, n), torch.randn(ROWS, k), torch.randn(n, k)
        gm, xm, wm = g.to_mkldnn(), x.to_mkldnn(), w.to_mkldnn()
        res = interleaved({
            "aten": lambda g=g, x=x: g.t() @ x,
            "onednn": lambda g=g, x=x: op(g.t().contiguous(), x.t().contiguous(), None, "none", [], ""),
            "bw": lambda gm=gm, xm=xm, wm=wm: bw(gm, xm, wm, True),
            "bw+convert": lambda g=g, x=x, wm=wm: bw(g.to_mkldnn(), x.to_mkldnn(), wm, True),
        }, 15, 10)
        flops = 2 * ROWS * k * n
        t = {key: statistics.median(v) for key, v in res.items()}
        labels = (("aten", "ATen mm"), ("onednn", "oneDNN linear with the copies"),
                  ("bw", "oneDNN backward-weights on MKLDNN tensors"),
                  ("bw+convert", "the same converting g, x"))
        text = ", ".join(f"{label} {t[key] * 1e3:.2f} ms ({flops / t[key] / 1e9:.0f} GFLOP/s)"
                         for key, label in labels)
        print(f"  g^T.x for {k}->{n}: {text}")


def bf16_weight_grads() -> None:
    """The bf16 step's weight gradient: ATen's bf16 `mm` gᵀ·x then the cast to the fp32
    parameter's dtype (what the fused linear does), against xᵀ·g transposed afterwards,
    `matmul` on a contiguous gᵀ, oneDNN's linear on transposed copies, and oneDNN's
    backward-weights primitive on bf16 g and x with the fp32 weight (it returns fp32). Each
    line also gives each candidate's largest error against the fp32 product of the same bf16
    operands: the primitive's equals `mm`'s, so it too rounds the result to bf16."""
    op = torch.ops.mkldnn._linear_pointwise
    bw = torch.ops.aten.mkldnn_linear_backward_weights
    for k, n in SHAPES:
        g, x = torch.randn(ROWS, n).bfloat16(), torch.randn(ROWS, k).bfloat16()
        w = torch.randn(n, k)
        cands = {
            "mm": lambda g=g, x=x: (g.t() @ x).float(),
            "xT.g, transposed": lambda g=g, x=x: (x.t() @ g).t().contiguous().float(),
            "matmul on gT": lambda g=g, x=x: torch.matmul(g.t().contiguous(), x).float(),
            "oneDNN linear": lambda g=g, x=x: op(g.t().contiguous(), x.t().contiguous(), None, "none",
                                                 [], "").float(),
            "backward-weights": lambda g=g, x=x, w=w: bw(g.to_mkldnn(), x.to_mkldnn(), w, False)[0],
        }
        exact = g.float().t() @ x.float()
        err = {key: (f() - exact).abs().max().item() for key, f in cands.items()}
        res = interleaved(cands, 7, 10)
        t = {key: statistics.median(v) * 1e3 for key, v in res.items()}
        text = ", ".join(f"{key} {t[key]:.3f} ms ({t['mm'] / t[key]:.2f}x, error {err[key]:.3g})"
                         for key in cands)
        print(f"  bf16 g^T.x for {k}->{n}: {text}")


def whole_step(pairs: int, override: str = "ONEDNN_INPUT_GRAD", what: str = "g.W") -> None:
    """The fp32 DT step with `capability.<override>` off and on in turn (blocks of 5 steps)."""
    tr = figures.make_trainer(figures.gym_config("dt"), figures.bench_dataset())

    def block(choice: str) -> None:  # 5 steps with the gradient from ATen's mm ("0") or oneDNN ("1")
        setattr(capability, override, choice == "1")
        capability.reset()
        for _ in range(5):
            tr.step()

    try:
        res = interleaved({"0": lambda: block("0"), "1": lambda: block("1")}, pairs, 1, warmup=2)
    finally:
        setattr(capability, override, None)
        capability.reset()
    ratios = sorted(a / b for a, b in zip(res["0"], res["1"], strict=True))
    aten, onednn = (statistics.median(res[key]) / 5 * 1e3 for key in ("0", "1"))
    spread = " / ".join(f"{r:.2f}" for r in (ratios[0], statistics.median(ratios), ratios[-1]))
    print(f"  fp32 DT step, {what}: ATen mm {aten:.1f} ms, oneDNN {onednn:.1f} ms, {aten / onednn:.3f}x "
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
    weight_grads()
    if bf16_supported():
        bf16_weight_grads()
    whole_step(args.pairs)
    whole_step(args.pairs, "ONEDNN_WEIGHT_GRAD", "g^T.x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
