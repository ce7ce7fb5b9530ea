"""Memory of an Atari evaluation at the full horizon: 10 Breakout episodes, peak RSS.

    .venv/bin/python benchmarks/atari_eval_memory.py [--episodes 10] [--transitions 3000]

Generates a small Breakout set in a scratch $CONDT_HOME, trains the paper's Atari DT (shrunk:
h 64, 2 layers, K 30) for a few steps, then evaluates `--episodes` episodes with the preset's
own horizon (eval.max_steps unset: 27,000 agent steps, ALE's 108,000-frame cap). A thread samples
the process's resident memory every 10 ms during the evaluation. Printed beside it: what a
history preallocated for the whole horizon in float32 would take (the layout before the rolling
window), for the same episodes and context.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time

from common import cpu_header

MB = 1024**2


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--transitions", type=int, default=3000, help="size of the generated set")
    args = parser.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers

    with tempfile.TemporaryDirectory(prefix="condt-atari-eval-") as home:
        os.environ["CONDT_HOME"] = home
        from condt.config import RunConfig
        from condt.data.generators import generate
        from condt.experiment import resolve_config
        from condt.train import Trainer

        dataset = generate("breakout", transitions=args.transitions, seed=0, progress=False)
        cfg = RunConfig(variant="dt", dataset="breakout").with_overrides({
            "model.embed_dim": 64, "model.n_layer": 2, "model.n_head": 4, "train.steps": 20,
            "train.batch_size": 8, "eval.episodes": args.episodes, "eval.every": 0})
        trainer = Trainer(resolve_config(cfg, dataset), dataset)
        trainer.run()

        before = rss_bytes()
        peak = [before]
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(0.01):
                peak[0] = max(peak[0], rss_bytes())

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        t0 = time.perf_counter()
        result = trainer.evaluate()
        seconds = time.perf_counter() - t0
        stop.set()
        sampler.join()

    K = trainer.cfg.model.context_length
    horizon = trainer.spec.max_ep_len
    frame_bytes = 4 * int(dataset.state_shape[-1]) * int(dataset.state_shape[-2]) * 4  # 4 frames, f32
    old = args.episodes * (horizon + K - 1) * frame_bytes
    out = {"episodes": args.episodes, "horizon": horizon, "context_length": K,
           "lengths": result.lengths.tolist(), "eval_seconds": round(seconds, 1),
           "rss_before_mb": round(before / MB), "rss_peak_mb": round(peak[0] / MB),
           "eval_growth_mb": round((peak[0] - before) / MB, 1),
           "whole_horizon_float32_mb": round(old / MB)}
    print(f"{args.episodes} Breakout episodes at the {horizon}-step horizon (lengths "
          f"{min(out['lengths'])}-{max(out['lengths'])}), {seconds:.1f} s: peak RSS "
          f"{out['rss_peak_mb']} MB, {out['eval_growth_mb']} MB above the trained process's "
          f"{out['rss_before_mb']} MB; a whole-horizon float32 history would be "
          f"{out['whole_horizon_float32_mb']} MB")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
