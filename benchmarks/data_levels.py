"""The gym datasets made from the committed SAC policies, at D4RL's sizes, beside D4RL's levels.

    CONDT_HOME=/tmp/condt-levels .venv/bin/python benchmarks/data_levels.py [ENV ...] [--seed S]
        [--quality medium-replay ...]

For each dataset of the named environments (default: all three) it generates the dataset at its
default size (medium 1M, medium-expert 2M, medium-replay the learner's own length), then prints
one JSON line: transitions, episodes, mean return, its normalised score and D4RL's, whether it is
within 20 % of D4RL's, and the seconds it took. A table for docs/datasets.md closes the output.
Environments without stored policies are skipped with a note. Use a fresh CONDT_HOME (or
--force) for a cold measurement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from common import cpu_header

ENVS = ("hopper", "halfcheetah", "walker2d")
QUALITIES = ("medium", "medium-replay", "medium-expert")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("envs", nargs="*", default=list(ENVS), choices=ENVS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="remake datasets already stored")
    parser.add_argument("--quality", action="append", choices=QUALITIES, default=None,
                        help="only these datasets of each environment (default: all three)")
    args = parser.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)
    from condt.data.catalog import d4rl_level, get_spec
    from condt.data.generators import generate
    from condt.data.generators.behaviour import has_policies

    rows = []
    for env in args.envs:
        if not has_policies(env):
            print(f"{env}: no stored policies (condt data train-policies {env}); skipped",
                  file=sys.stderr)
            continue
        for quality in args.quality or QUALITIES:
            name = f"{env}-{quality}"
            t0 = time.perf_counter()
            ds = generate(name, seed=args.seed, progress=False, force=args.force, learner="sac")
            s = ds.summary()
            lv = d4rl_level(get_spec(name), s["return_mean"])
            rows.append({"name": name, "transitions": s["transitions"], "episodes": s["episodes"],
                         "return_mean": round(s["return_mean"], 1), **lv,
                         "seconds": round(time.perf_counter() - t0, 1)})
            print(json.dumps(rows[-1]), flush=True)
    print("\n| dataset | transitions | ours (normalised) | D4RL | within 20 % | seconds |")
    print("|---|---:|---:|---:|:---:|---:|")
    for r in rows:
        print(f"| {r['name']} | {r['transitions']:,} | {r['normalised']:.1f} | "
              f"{r['d4rl_normalised']:.1f} | {'yes' if r['within'] else 'no'} | {r['seconds']} |")


if __name__ == "__main__":
    main()
