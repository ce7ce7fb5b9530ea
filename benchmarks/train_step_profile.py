"""Where the train step's time goes: torch.profiler over the bench's DT step (gym config, the data
of `benchmarks/figures.py train-step`), the ops sorted by their own CPU time.

    .venv/bin/python benchmarks/train_step_profile.py [--steps 10] [--precision fp32|bf16] [--rows 25]
"""

from __future__ import annotations

import argparse
import sys

import figures
from common import cpu_header
from torch.profiler import ProfilerActivity, profile


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=figures._positive, default=10)
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--rows", type=figures._positive, default=25)
    args = ap.parse_args(argv)
    print(cpu_header())
    trainer = figures.make_trainer(figures.gym_config("dt", **{"train.precision": args.precision}),
                                   figures.bench_dataset())
    for _ in range(5):  # warm-up: oneDNN primitives, the allocator
        trainer.step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.steps):
            trainer.step()
    print(f"{args.steps} {args.precision} steps")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows,
                                    max_name_column_width=40))
    return 0


if __name__ == "__main__":
    sys.exit(main())
