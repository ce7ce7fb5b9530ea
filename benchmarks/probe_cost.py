"""The state-information probe's cost beside the evaluation it runs with.

    .venv/bin/python benchmarks/probe_cost.py [--episodes 10] [--threads 1] [--stored [--dataset NAME]]

The paper's ConDT on the tests' small real Hopper dataset (30 episodes of noisy linear policies),
or with `--stored` on a dataset in $CONDT_HOME (`--dataset`, default hopper-medium: `condt data
generate hopper-medium`), untrained: `Trainer.state_information()` (the probe: 2,000 steps, the
readers of `condt.state_probe` on two tokens, with intervals and nulls) timed against
`Trainer.evaluate()` (`--episodes` batched episodes), interleaved. An untrained hopper
falls within a few dozen steps, so this evaluation is about the cheapest there is: the share
printed is an upper bound for trained models, whose episodes run longer.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from common import interleaved, rollout_dataset

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.train import Trainer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--stored", action="store_true", help="a dataset from $CONDT_HOME")
    ap.add_argument("--dataset", default="hopper-medium", help="with --stored: which one")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.stored:
        from condt.data.registry import load_dataset
    ds = load_dataset(args.dataset) if args.stored else rollout_dataset()
    name = args.dataset if args.stored else "hopper-medium"
    cfg = resolve_config(RunConfig(variant="condt", dataset=name).with_overrides(
        {"eval.episodes": args.episodes}), ds)
    trainer = Trainer(cfg, ds)
    times = interleaved({"probe": trainer.state_information, "evaluation": trainer.evaluate},
                        reps=args.reps, inner=1, warmup=1)
    probe, evaluation = (statistics.median(times[k]) for k in ("probe", "evaluation"))
    print(f"threads {args.threads}, {trainer.state_probe.idx.size} probe steps, {args.episodes} episodes")
    print(f"probe       {probe * 1e3:8.1f} ms (median of {args.reps})")
    print(f"evaluation  {evaluation * 1e3:8.1f} ms")
    print(f"probe / evaluation: {probe / evaluation:.3f}")


if __name__ == "__main__":
    main()
