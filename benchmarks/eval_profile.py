"""Where the batched evaluation's time goes: torch.profiler over the evaluation of
`benchmarks/figures.py eval` (its model and data, 100 Hopper episodes batched, the caches on), the
ops sorted by their own CPU time. The physics (`env.step`) is the part of the wall time that the
table's ops do not cover; the time to make the evaluation's envs anew is printed beside it (the
evaluation keeps them between calls: `condt.envs.take_envs`).

    .venv/bin/python benchmarks/eval_profile.py [--episodes 100] [--steps 100] [--rows 25] [--no-cache]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import figures
from common import cpu_header
from torch.profiler import ProfilerActivity, profile


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=figures._positive, default=100)
    ap.add_argument("--steps", type=figures._positive, default=100)
    ap.add_argument("--rows", type=figures._positive, default=25)
    ap.add_argument("--no-cache", action="store_true",
                    help="recompute every window (the bench's context row)")
    args = ap.parse_args(argv)
    from condt.envs import make_env
    from condt.evaluate import evaluate

    print(cpu_header())
    tr = figures._eval_model(figures.bench_dataset())
    spec = replace(tr.spec, env_kwargs={"terminate_when_unhealthy": False})
    inputs = figures._policy_inputs(tr)

    def run() -> float:
        return evaluate(tr.model, spec, inputs, args.episodes, 3600.0, batched=True, max_steps=args.steps,
                        min_rows=32, cache=not args.no_cache).seconds

    run()  # warm-up: oneDNN primitives, the allocator
    plain = run()
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    profiled = time.perf_counter() - t0
    physics = figures._physics_seconds(spec, args.episodes * args.steps)
    t0 = time.perf_counter()  # what the env pool saves each evaluation (`condt.envs.take_envs`)
    for env in [make_env(spec, max_episode_steps=args.steps) for _ in range(args.episodes)]:
        env.close()
    making = time.perf_counter() - t0
    print(f"{args.episodes} episodes x {args.steps} steps, caches {'off' if args.no_cache else 'on'}: "
          f"{plain:.2f} s unprofiled ({profiled:.2f} s profiled); physics alone {physics:.2f} s; "
          f"making its {args.episodes} envs anew {making:.3f} s (kept between evaluations instead)")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows,
                                    max_name_column_width=40))
    return 0


if __name__ == "__main__":
    sys.exit(main())
