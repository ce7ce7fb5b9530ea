"""What pre-training does to the state tokens, for several recipes: docs/reproduction.md's
"Beyond the block" and "Hidden, not erased".

    .venv/bin/python docs/reproduction/pretraining_probe.py [--steps 3000] [--seeds 0 1] [--only NAME ...]

On the hopper-medium in $CONDT_HOME (`condt data generate hopper-medium`), each recipe pre-trains
ConDT's embeddings for `--steps` steps (the Trainer directly, one thread, no MLflow) and reads the
state out of the state token every `--every` steps with the run's own probe (condt/state_probe.py:
held-out R² over trajectories, the linear and the cosine-kNN reader), at three places:

- ``pre``: the token as the embeddings make it (e_s(s) ⊙ z_g), before τ_t and the LayerNorm;
- ``ln(pre)``: the same token through the input LayerNorm, without τ_t (not a token the GPT sees:
  it tells what τ_t alone does to the read-out);
- ``post``: the GPT's input, LN(e_s(s) ⊙ z_g + τ_t).

and measures the two parts of the GPT's input at the end: the spread of the state token over the
probe's steps (√ of its covariance's trace) against the spread of τ_t over the same steps'
timesteps. Recipes: the paper preset (return-bucket positives, L_SimRCRL, 6e-3), the same with
trajectory-window positives, with the code's NT-Xent loss, with z_g frozen (the return embedding
untrained during pre-training), ConDT w/o Prod under the paper preset,
and the paper preset at 1e-4 and at the code's effective 6e-7. One line per recipe and seed, then
a JSON summary.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from condt.config import RunConfig
from condt.data.registry import load_dataset
from condt.presets import resolve_config
from condt.state_probe import read_out
from condt.train import Trainer

RECIPES = {
    "paper (return buckets, SimRCRL, 6e-3)": ("condt", {}),
    "paper, trajectory-window positives": ("condt", {"contrastive.classes": "trajectory_window",
                                                     "contrastive.samples_per_class": 3}),
    "paper, NT-Xent loss": ("condt", {"contrastive.loss": "ntxent"}),
    "paper, z_g frozen": ("condt", {"train.pretrain_freeze_return": True}),
    "ConDT w/o Prod, paper": ("condt_wo_prod", {}),
    "paper at 1e-4": ("condt", {"train.pretrain_lr": 1e-4}),
    "paper at the code's 6e-7": ("condt", {"train.pretrain_lr": 6.03217e-7}),
}
PLACES = ("pre", "ln(pre)", "post")


def read(trainer: Trainer) -> dict[str, float]:
    """R² of the normalised state from the state token at `PLACES`, linear and kNN, and the
    spreads of the state token and of τ_t over the probe's steps."""
    probe = trainer.state_probe
    idx, split = probe.idx, probe.split
    rng = np.random.default_rng(0)
    tokens = trainer.step_tokens(idx)
    model = trainer.model
    with torch.no_grad():
        ln_pre = model.embed_ln(tokens["pre"]).float()
        steps = torch.from_numpy(np.minimum(trainer.ds.timesteps[idx], trainer.cfg.model.max_ep_len - 1))
        tau = model.embed_timestep(steps.to(trainer.device)).float().cpu()
    x = {"pre": tokens["pre"], "ln(pre)": ln_pre, "post": tokens["state"]}
    out = {}
    for place in PLACES:
        for reader in ("linear", "knn"):
            got = read_out(reader, x[place].numpy(), probe._targets["state"], split, rng)
            out[f"{place} {reader}"] = got["r2"]
    spread = lambda m: float(torch.sqrt(torch.var(m.double(), dim=0).sum()))  # noqa: E731
    out["state token spread"] = spread(tokens["pre"])
    out["tau spread"] = spread(tau)
    return out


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
            curve = [(0, read(trainer))]
            losses = []
            while trainer.step_count < args.steps:
                losses.append(float(trainer.step()["loss/contrastive"]))
                if trainer.step_count % args.every == 0:
                    curve.append((trainer.step_count, read(trainer)))
            row = {"recipe": name, "seed": seed, "curve": curve,
                   "loss_first_100": float(np.mean(losses[:100])),
                   "loss_last_100": float(np.mean(losses[-100:]))}
            out.append(row)
            first, last = curve[0][1], curve[-1][1]
            print(f"{name} seed {seed}: " + "; ".join(
                f"{k} {first[k]:.2f} → {last[k]:.2f}" for k in first) +
                f"; L_con {row['loss_first_100']:.3f} → {row['loss_last_100']:.3f}", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
