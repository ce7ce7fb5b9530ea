"""Timing of full-size hopper generation: medium, medium-replay, medium-expert (the target:
all three at 1M transitions each in <= 15 minutes on 2 cores).

    CONDT_HOME=/tmp/condt-bench .venv/bin/python benchmarks/data_generate_hopper.py [--transitions N]

The ARS learner trains once (first dataset) and is reused from the policy cache by the others;
the printout splits the time accordingly. Use a fresh CONDT_HOME for a cold measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from common import cpu_header


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--transitions", type=int, default=1_000_000)
    parser.add_argument("--ars-steps", type=int, default=None, help="default: the hopper default")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers
    from condt.data.generators import generate

    budget = {} if args.ars_steps is None else {"ars_steps": args.ars_steps}
    rows, t_all = [], time.perf_counter()
    for name in ("hopper-medium", "hopper-medium-replay", "hopper-medium-expert"):
        t0 = time.perf_counter()
        ds = generate(name, transitions=args.transitions, seed=args.seed, progress=False,
                      force=True, **budget)
        s = ds.summary()
        rows.append({"name": name, "seconds": round(time.perf_counter() - t0, 1),
                     "transitions": s["transitions"], "episodes": s["episodes"],
                     "return_mean": round(s["return_mean"], 1),
                     "policy_returns": ds.metadata.get("policy_returns"),
                     "train_seconds": ds.metadata.get("behaviour", {}).get("train_seconds"),
                     "from_cache": "from_cache" in ds.metadata.get("behaviour", {})})
        print(json.dumps(rows[-1]), flush=True)
    total = time.perf_counter() - t_all
    print(f"total {total:.1f} s ({total / 60:.1f} min) for 3 x {args.transitions} transitions on "
          f"{os.cpu_count()} cores; target <= 900 s")


if __name__ == "__main__":
    main()
