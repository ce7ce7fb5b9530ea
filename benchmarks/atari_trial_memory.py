"""Peak RSS of one Atari trial, as the service runs it: the default `memory_gb` an Atari sweep's
trials reserve on Ray (`service.resources.ATARI_MEMORY_GB`).

    .venv/bin/python benchmarks/atari_trial_memory.py [--transitions 3000 20000] [--variant dt]

For each size: generates a Breakout set in a scratch $CONDT_HOME, then, in a fresh process,
`condt.experiment.prepare` + `run` (no MLflow) with the paper's Atari preset (Table 5: B = 128,
K = 30, its model) for a few steps and one short evaluation episode, and prints that process's
peak RSS (getrusage). The data's share grows with the transitions (7101 B each in memory,
docs/datasets.md); the rest — torch, the ALE, the batches, the model — does not.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from common import cpu_header

GB = 1024**3
TRIAL = """
import json, resource, sys
from condt.config import RunConfig
from condt.experiment import prepare, run
cfg = RunConfig(variant=sys.argv[1], dataset="breakout").with_overrides({
    "train.steps": 4, "train.pretrain_steps": 2, "train.log_every": 2, "eval.episodes": 1,
    "eval.every": 0, "eval.max_steps": 200, "eval.state_probe_size": 0})
run(prepare(cfg, track=False))
print(json.dumps({"peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, nargs="+", default=[3000, 20000])
    parser.add_argument("--variant", default="dt")
    args = parser.parse_args()
    print(cpu_header(), file=sys.stderr, flush=True)
    for n in args.transitions:
        with tempfile.TemporaryDirectory(prefix="condt-atari-trial-") as home:
            env = {**os.environ, "CONDT_HOME": home, "MINARI_DATASETS_PATH": f"{home}/datasets"}
            subprocess.run([sys.executable, "-c", "import sys; from condt.data.generators import "
                            "generate; generate('breakout', transitions=int(sys.argv[1]), seed=0, "
                            "progress=False)", str(n)], env=env, check=True)
            out = subprocess.run([sys.executable, "-c", TRIAL, args.variant], env=env, check=True,
                                 capture_output=True, text=True).stdout
            peak = json.loads(out.strip().splitlines()[-1])["peak_rss"]
            print(json.dumps({"transitions": n, "variant": args.variant,
                              "peak_rss_gb": round(peak / GB, 3)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
