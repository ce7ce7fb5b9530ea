"""What pre-training does to the state tokens, for several recipes: docs/reproduction.md's
"Beyond the block".

    .venv/bin/python docs/reproduction/pretraining_probe.py [--steps 3000] [--seeds 0 1]

On the hopper-medium in $CONDT_HOME (`condt data generate hopper-medium`), each recipe pre-trains
ConDT's embeddings for `--steps` steps (the Trainer directly, one thread, no MLflow) and reports the
state-information probe (`probe/state_r2`, held-out R² of the normalised state read from the state
token) every `--every` steps, and the return-to-go R² at the end. Recipes: the paper preset
(return-bucket positives, L_SimRCRL, 6e-3), the same with trajectory-window positives
(`contrastive.classes`), with the code's NT-Xent loss, ConDT w/o Prod under the paper preset, and
the paper preset at the code's effective 6e-7. Prints one line per recipe and seed, and a JSON
summary at the end.
"""

from __future__ import annotations

import argparse
import json

import torch

from condt.config import RunConfig
from condt.data.registry import load_dataset
from condt.presets import resolve_config
from condt.train import Trainer

RECIPES = {
    "paper (return buckets, SimRCRL, 6e-3)": ("condt", {}),
    "paper, trajectory-window positives": ("condt", {"contrastive.classes": "trajectory_window",
                                                     "contrastive.samples_per_class": 3}),
    "paper, NT-Xent loss": ("condt", {"contrastive.loss": "ntxent"}),
    "ConDT w/o Prod, paper": ("condt_wo_prod", {}),
    "paper at the code's 6e-7": ("condt", {"train.pretrain_lr": 6.03217e-7}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--only", nargs="*", help="recipe names to run (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset("hopper-medium")
    out = []
    for name, (variant, overrides) in RECIPES.items():
        if args.only and name not in args.only:
            continue
        for seed in args.seeds:
            cfg = RunConfig(variant=variant, dataset="hopper-medium", seed=seed).with_overrides(
                {"train.pretrain_steps": args.steps, "train.steps": 1, "eval.episodes": 0, **overrides})
            trainer = Trainer(resolve_config(cfg, ds), ds)
            curve = [(0, trainer.state_information()["probe/state_r2"])]
            losses = []
            while trainer.step_count < args.steps:
                losses.append(float(trainer.step()["loss/contrastive"]))
                if trainer.step_count % args.every == 0:
                    curve.append((trainer.step_count, trainer.state_information()["probe/state_r2"]))
            final = trainer.state_information()
            row = {"recipe": name, "seed": seed, "state_r2": curve,
                   "return_r2": final["probe/return_r2"], "action_r2": final.get("probe/action_r2"),
                   "loss_first_100": sum(losses[:100]) / max(len(losses[:100]), 1),
                   "loss_last_100": sum(losses[-100:]) / max(len(losses[-100:]), 1)}
            out.append(row)
            print(f"{name:40s} seed {seed}: state R² " + " → ".join(f"{v:.2f}" for _, v in curve)
                  + f"; return R² {row['return_r2']:.2f}; L_con {row['loss_first_100']:.3f} → "
                  f"{row['loss_last_100']:.3f}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
