"""Train-step time of the five variants on the paper's gym config (CPU, this machine).

K 20, 128-d, 3 layers, 1 head, B 64, B_C 64 (Tables 4 and 6), parallel mode for the contrastive
variants (L_DT + beta L_SimRCRL every step). Data: a small real Hopper-v5 rollout dataset, so the
numbers include batch sampling. Prints median/min/max over repetitions.

    .venv/bin/python benchmarks/train_step_variants.py [--steps 30] [--reps 5] [--fidelity paper]
"""

from __future__ import annotations

import argparse
import json
import statistics

import torch
from common import bf16_supported, cpu_header, cpu_info, interleaved, rollout_dataset

from condt.config import VARIANT_LABELS, VARIANTS, RunConfig
from condt.experiment import resolve_config
from condt.train import Trainer


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--fidelity", default="paper", choices=["paper", "reference"])
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.precision == "bf16" and not bf16_supported():
        print(f"{cpu_header()}\nbf16: not supported on this CPU (no oneDNN bf16 linear or no native "
              "bf16: bf16 trains on fp32 GEMMs or the plain path, slower than fp32)")
        return
    ds = rollout_dataset(episodes=60, max_steps=300)
    trainers = {}
    for variant in VARIANTS:
        cfg = RunConfig(variant=variant, dataset="hopper-medium", fidelity=args.fidelity).with_overrides(
            {"train.pretrain_steps": 0, "train.beta": 0.1 if variant.startswith("condt") else 0.0,
             "train.precision": args.precision, "eval.episodes": 0})
        trainers[variant] = Trainer(resolve_config(cfg, ds), ds)
    # the variants take turns within each repetition, so a slow spell of the machine hits all
    times = interleaved({v: tr.step for v, tr in trainers.items()}, args.reps, args.steps, warmup=5)
    rows = [{"variant": v, "label": VARIANT_LABELS[v], "median_ms": statistics.median(times[v]) * 1000,
             "min_ms": min(times[v]) * 1000, "max_ms": max(times[v]) * 1000,
             "params": sum(p.numel() for p in trainers[v].model.parameters())} for v in VARIANTS]
    base = rows[0]["median_ms"]
    if args.json:
        print(json.dumps({"threads": torch.get_num_threads(), "cpu": cpu_info(), "rows": rows}, indent=2))
        return
    print(f"train step, gym config (K 20, h 128, 3 layers, B 64, B_C 64), {args.fidelity} fidelity, "
          f"{args.precision}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(cpu_header())
    print(f"{'variant':<16}{'median ms':>10}{'min':>8}{'max':>8}{'vs DT':>8}{'params':>10}")
    for r in rows:
        print(f"{r['label']:<16}{r['median_ms']:>10.1f}{r['min_ms']:>8.1f}{r['max_ms']:>8.1f}"
              f"{r['median_ms'] / base:>8.2f}{r['params']:>10,}")


if __name__ == "__main__":
    main()
