"""What a trial costs on this machine's accelerator: the train-step rate of each of the five
variants, the evaluation's rate, and the projected time of one full gym trial.

    .venv/bin/python benchmarks/gpu.py                       # the GPU if torch sees one, else the CPU
    .venv/bin/python benchmarks/gpu.py --precision bf16 --compile
    .venv/bin/python benchmarks/gpu.py --device cpu --tiny   # a quick check that it runs (no figures)

The models are the paper's gym config (Hopper: K 20, h 128, 3 layers, 1 head, B 64, B_C 64,
Tables 4 and 6), trained as a trial trains them (`condt.train.Trainer`: on a GPU the dataset
and the batch draws on the device); the data is a small real Hopper-v5 rollout dataset, so the
rates include sampling. A step's time is the mean over `--steps` steps after `--warmup`, the
device synchronised before and after. The contrastive variants are timed in parallel mode
(L_DT + beta L_SimRCRL each step) and, where the paper pre-trains them, their pre-training step
(L_SimRCRL alone) too.

The evaluation is `--episodes` Hopper episodes batched for `--eval-steps` steps each (the DT's
model; unhealthy termination off, so every episode runs that long), in environment steps per
second: its forwards on the device and MuJoCo's physics on the CPU.

The projection is one paper-fidelity hopper-medium trial per variant: its pre-training steps
at the pre-training rate, its 100,000 main steps at the step rate, and its evaluations (every
10,000 steps: 10 of 100 episodes) at the evaluation rate with every episode at the 1,000-step
horizon (an upper bound: episodes that fall end sooner). The probes and the t-SNE export are
left out. `--tiny` shrinks every size to check the script itself; its figures mean nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import Any

import torch
from common import cpu_header, rollout_dataset

from condt.config import VARIANT_LABELS, VARIANTS, RunConfig
from condt.evaluate import evaluate
from condt.experiment import resolve_config
from condt.presets import resolve
from condt.train import Trainer

TINY = {"model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 5, "train.batch_size": 16,
        "contrastive.batch_size": 8, "contrastive.num_buckets": 16}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def device_line(device: torch.device) -> str:
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        return (f"{device} ({props.name}, {props.total_memory / 2**30:.0f} GiB), torch {torch.__version__}, "
                f"CUDA {torch.version.cuda}")
    return f"cpu ({cpu_header()}), torch {torch.__version__}, {torch.get_num_threads()} threads"


def trainer_for(variant: str, ds, device: str, args) -> Trainer:
    """The paper's gym config of `variant` on `ds`, as its trial trains it on `device`."""
    overrides: dict[str, Any] = {"device": device, "train.precision": args.precision,
                                 "train.compile": args.compile, "eval.episodes": 0,
                                 "eval.export_embeddings": False, "eval.state_probe_size": 0}
    if variant in ("condt", "condt_wo_prod"):
        overrides["train.beta"] = 0.1  # parallel mode in the main phase
    if args.tiny:
        overrides.update(TINY)
    cfg = RunConfig(variant=variant, dataset="hopper-medium").with_overrides(overrides)
    return Trainer(resolve_config(cfg, ds), ds)


def step_seconds(trainer: Trainer, at: int, steps: int, warmup: int) -> float:
    """Mean seconds of a step from step `at` on (before the pre-training's end: a pre-training
    step; after it: a main step)."""
    trainer.jump_to(at)
    for _ in range(warmup):
        trainer.step()
    _sync(trainer.device)
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.step()
    _sync(trainer.device)
    return (time.perf_counter() - t0) / steps


def eval_rate(trainer: Trainer, episodes: int, steps: int) -> float:
    """Environment steps per second of a batched evaluation of `episodes` episodes of `steps` steps."""
    spec = replace(trainer.spec, env_kwargs={**trainer.spec.env_kwargs, "terminate_when_unhealthy": False})
    inputs = trainer.policy_inputs()
    evaluate(trainer.model, spec, inputs, min(episodes, 2), 3600.0, max_steps=3,
             device=trainer.device)  # warm-up
    out = evaluate(trainer.model, spec, inputs, episodes, 3600.0, max_steps=steps, device=trainer.device)
    return float(out.lengths.sum()) / out.seconds


def full_trial(variant: str, pretrain_s: float | None, step_s: float,
               env_steps_per_s: float) -> dict[str, Any]:
    """One paper-fidelity hopper-medium trial of `variant`, projected from the measured rates."""
    cfg = resolve(RunConfig(variant=variant, dataset="hopper-medium"))
    evals = len(cfg.evaluation_steps())
    horizon = cfg.eval.max_steps or cfg.model.max_ep_len
    pretrain = cfg.train.pretrain_steps * (pretrain_s if pretrain_s is not None else step_s)
    train = cfg.train.steps * step_s
    evaluation = evals * cfg.eval.episodes * horizon / env_steps_per_s
    return {"pretrain_steps": cfg.train.pretrain_steps, "steps": cfg.train.steps, "evaluations": evals,
            "episodes": cfg.eval.episodes, "horizon": horizon, "pretrain_s": pretrain, "train_s": train,
            "eval_s": evaluation, "total_s": pretrain + train + evaluation}


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto", help="auto (CUDA where torch sees it), cuda, cuda:N or cpu")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--compile", action="store_true", help="train.compile: torch.compile the forward")
    ap.add_argument("--steps", type=int, default=50, help="timed steps per variant")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes, batched")
    ap.add_argument("--eval-steps", type=int, default=200, help="steps of each evaluation episode")
    ap.add_argument("--tiny", action="store_true", help="tiny model, steps and evaluation: checks the script")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.tiny:
        args.steps, args.warmup = min(args.steps, 3), min(args.warmup, 1)
        args.episodes, args.eval_steps = min(args.episodes, 2), min(args.eval_steps, 10)
    ds = rollout_dataset(episodes=60, max_steps=300)
    rows, env_rate = [], None
    device = None
    for variant in VARIANTS:
        trainer = trainer_for(variant, ds, args.device, args)
        device = trainer.device
        pre = trainer.cfg.train.pretrain_steps
        pretrain_s = step_seconds(trainer, 0, args.steps, args.warmup) if pre else None
        step_s = step_seconds(trainer, pre, args.steps, args.warmup)
        if env_rate is None:  # DT's model: the evaluation's rate
            env_rate = eval_rate(trainer, args.episodes, args.eval_steps)
        rows.append({"variant": variant, "label": VARIANT_LABELS[variant], "step_ms": step_s * 1e3,
                     "steps_per_s": 1 / step_s,
                     "pretrain_step_ms": None if pretrain_s is None else pretrain_s * 1e3,
                     "full_trial": full_trial(variant, pretrain_s, step_s, env_rate)})
        del trainer
    head = {"device": device_line(device), "precision": args.precision, "compile": args.compile,
            "tiny": args.tiny, "eval_env_steps_per_s": env_rate, "eval_episodes": args.episodes,
            "eval_steps": args.eval_steps, "rows": rows}
    if args.json:
        print(json.dumps(head, indent=2))
        return 0
    size = ("tiny sizes (checks the script; no figure)" if args.tiny
            else "gym config (K 20, h 128, 3 layers, B 64, B_C 64)")
    print(f"device: {head['device']}")
    print(f"{size}, {args.precision}{', compiled' if args.compile else ''}; batches drawn "
          f"{'on the device' if device.type != 'cpu' else 'by the host samplers'}")
    print(f"{'variant':<16}{'step ms':>9}{'steps/s':>9}{'pre-train ms':>14}{'full trial':>12}")
    for r in rows:
        pre = "-" if r["pretrain_step_ms"] is None else f"{r['pretrain_step_ms']:.2f}"
        print(f"{r['label']:<16}{r['step_ms']:>9.2f}{r['steps_per_s']:>9.0f}{pre:>14}"
              f"{_hours(r['full_trial']['total_s']):>12}")
    trial = rows[0]["full_trial"]
    print(f"evaluation: {args.episodes} episodes x {args.eval_steps} steps batched: "
          f"{env_rate:,.0f} env steps/s "
          f"(forwards on {device}, physics on the CPU)")
    print(f"full trial (paper, hopper-medium): pre-training where the paper does it + "
          f"{trial['steps']:,} steps "
          f"+ {trial['evaluations']} evaluations x {trial['episodes']} episodes x {trial['horizon']} steps; "
          f"DT: {_hours(trial['train_s'])} training + {_hours(trial['eval_s'])} evaluation")
    return 0


if __name__ == "__main__":
    sys.exit(main())
