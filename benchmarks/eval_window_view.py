"""The evaluation's window read as a view of the caches (`_Rollout._rows`, the default while
every episode lives) against the gather of its rows (`aten::index`), in one process: one lane
of `--episodes` Hopper episodes on one thread (the bench's model and data), the two taking turns,
`--pairs` pairs; prints both times per pair and the gather's over the view's.

    .venv/bin/python benchmarks/eval_window_view.py [--episodes 50] [--steps 100] [--pairs 8]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace

import figures
import numpy as np
import torch
from common import cpu_header


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=figures._positive, default=50)
    ap.add_argument("--steps", type=figures._positive, default=100)
    ap.add_argument("--pairs", type=figures._positive, default=8)
    args = ap.parse_args(argv)
    import condt.evaluate as ev

    print(cpu_header())
    torch.set_num_threads(1)
    tr = figures._eval_model(figures.bench_dataset())
    spec = replace(tr.spec, env_kwargs={"terminate_when_unhealthy": False})
    inputs = figures._policy_inputs(tr)
    ways = {"view": ev._Rollout._rows, "gather": lambda self, live_idx: self._padded(live_idx)}
    times: dict[str, list[float]] = {k: [] for k in ways}
    returns: dict[str, np.ndarray] = {}
    try:
        ev.evaluate(tr.model, spec, inputs, args.episodes, 3600.0, max_steps=args.steps, lanes=1)
        for i in range(args.pairs):
            for name in (("view", "gather") if i % 2 == 0 else ("gather", "view")):
                ev._Rollout._rows = ways[name]
                r = ev.evaluate(tr.model, spec, inputs, args.episodes, 3600.0, max_steps=args.steps, lanes=1)
                times[name].append(r.seconds)
                returns[name] = r.returns
    finally:
        ev._Rollout._rows = ways["view"]
    ratios = [g / v for g, v in zip(times["gather"], times["view"], strict=True)]
    same = bool(np.array_equal(returns["view"], returns["gather"]))
    for name, ts in times.items():
        print(f"{name:6s} " + " ".join(f"{t:.3f}" for t in ts) + " s")
    print(f"gather / view per pair: min {min(ratios):.3f}, median {statistics.median(ratios):.3f}, "
          f"max {max(ratios):.3f}; the same returns: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
