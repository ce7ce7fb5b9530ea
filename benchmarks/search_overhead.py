"""What a search's Tune objects cost the scheduler, against the tick they run in.

    .venv/bin/python benchmarks/search_overhead.py [--trials N] [--reps N] [--json]

The service keeps Tune's objects in the database and restores them for each decision
(`service.search`), so a decision costs a restore, the call and a save. This times, as medians of
`--reps`:

* ASHA: one run's result judged (`EarlyStopper.consider` with its restore and save) with
  `--trials` runs already recorded at the rungs;
* Optuna: one configuration completed and the next suggested (`Suggester` restore, `complete`,
  `suggest`, save) after `--trials` completed configurations;
* the grid/random expansion of 100 configurations by Tune's `BasicVariantGenerator`;
* `import ray.tune` in a fresh process (paid once per controller process).

Each is printed beside the scheduler's default poll interval (`CONDT_POLL_INTERVAL_S`, 1 s) as
the share of one tick it takes: the peer here is the tick itself.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import cpu_header

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TICK_S = 1.0


def _median(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers

    from service.search.searchers import Suggester, expand
    from service.search.stopping import EarlyStopper

    asha = {"space": {"train.lr": {"loguniform": [1e-5, 1e-2]}}, "metric": "loss/dt", "mode": "min",
            "early_stop": "asha", "asha": {"reduction_factor": 2.0}, "num_samples": 100, "seed": 0}
    stopper = EarlyStopper(asha, None)
    kw = {"max_t": 1000, "grace_period": 50}
    for i in range(args.trials):
        for step in (50, 100, 200, 400, 800):
            stopper.consider(str(i), "dt|hopper-medium", step, 1.0 / (1 + i), **kw)
    state = stopper.dump()
    counter = iter(range(10**6))

    def judge() -> None:
        s = EarlyStopper(asha, state)
        s.consider(f"new{next(counter)}", "dt|hopper-medium", 50, 0.5, **kw)
        s.dump()

    optuna = {**asha, "algorithm": "optuna", "early_stop": None, "num_samples": args.trials + args.reps + 5}
    sug = Suggester(optuna, None)
    for i in range(args.trials):
        sug.suggest(i)
        sug.complete(i, 1.0 / (1 + i))
    sug.suggest(args.trials)
    ostate = sug.dump()

    def advance() -> None:
        s = Suggester(optuna, ostate)
        s.complete(args.trials, 0.3)
        s.suggest(args.trials + 1)
        s.dump()

    random100 = {"space": {"train.lr": {"loguniform": [1e-5, 1e-2]}, "model.dropout": {"uniform": [0, 0.3]}},
                 "num_samples": 100, "seed": 0}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import ray.tune"], check=True)
    import_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    import_s -= time.perf_counter() - t0  # the interpreter's own start

    rows = {
        "asha_decision_s": _median(judge, args.reps),
        "optuna_advance_s": _median(advance, max(3, args.reps // 4)),
        "expand_100_configs_s": _median(lambda: expand(random100), 3),
        "import_ray_tune_s": import_s,
    }
    out = {k: {"seconds": round(v, 4), "share_of_tick": round(v / TICK_S, 4)} for k, v in rows.items()}
    out["state_bytes"] = {"asha": len(state), "optuna": len(ostate)}
    out["trials_recorded"] = args.trials
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"search overhead with {args.trials} runs/configurations recorded (tick = {TICK_S:g} s)")
    for k, v in rows.items():
        print(f"  {k:24s} {v * 1000:9.1f} ms   {v / TICK_S:7.1%} of a tick")
    print(f"  saved state: ASHA {len(state):,} B, Optuna {len(ostate):,} B")


if __name__ == "__main__":
    main()
