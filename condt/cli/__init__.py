"""The core's commands: train, presets, data.

It wires the core's entry points to argparse and imports the heavy modules lazily so
`condt --help` is instant. `condt data ...` lives in `condt.cli.data`; `condt.cli.http` is the
small HTTP client of the REST API that the top floor's commands use. The commands that use the
service's code, `serve`, `demo` and `sweep` (a client that reads the service's estimate model),
are the top floor's (`lab.cli`), which the `condt` console script runs: this package imports no
service, worker or dashboard code.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Callable
from typing import Any

from condt.settings import set_environment

set_environment({"HF_HUB_OFFLINE": "1", "MLFLOW_DISABLE_TELEMETRY": "true", "RAY_USAGE_STATS_ENABLED": "0"},
                keep_set=True)


def _build_config(args: argparse.Namespace):
    from condt.config import RunConfig, load_config_file, parse_set_option

    data: dict[str, Any] = load_config_file(args.config) if args.config else {}
    cfg = RunConfig.model_validate(data)
    overrides: dict[str, Any] = {}
    for key in ("variant", "dataset", "seed", "fidelity", "device"):
        if getattr(args, key, None) is not None:
            overrides[key] = getattr(args, key)
    if args.steps is not None:
        overrides["train.steps"] = args.steps
    if args.pretrain_steps is not None:
        overrides["train.pretrain_steps"] = args.pretrain_steps
    if args.eval_every is not None:
        overrides["eval.every"] = args.eval_every
    if args.eval_episodes is not None:
        overrides["eval.episodes"] = args.eval_episodes
    for item in args.set or []:
        key, value = parse_set_option(item)
        overrides[key] = value
    return cfg.with_overrides(overrides)


def budget_line(cfg) -> str:
    """What a resolved run will do, phase by phase, with the flag that changes each: the paper's
    presets pre-train 100,000 steps before the main phase, which otherwise looks like a hang."""
    t, e = cfg.train, cfg.eval
    phases = []
    if t.pretrain_steps:
        phases.append(f"{t.pretrain_steps:,} pre-training steps (--pretrain-steps)")
    phases.append(f"{t.steps:,} main steps (--steps)")
    evals = (f"{e.episodes} evaluation episodes every {e.every:,} main steps and at the end "
             "(--eval-episodes, --eval-every)" if e.episodes and e.every else
             f"{e.episodes} evaluation episodes at the end (--eval-episodes)" if e.episodes else
             "no evaluation (--eval-episodes)")
    return f"{cfg.variant} on {cfg.dataset} ({cfg.fidelity} preset): {', then '.join(phases)}; {evals}"


def cmd_train(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from condt.data.registry import DatasetNotAvailable

    try:
        cfg = _build_config(args)
    except (ValueError, ValidationError, FileNotFoundError) as exc:
        print(f"condt train: invalid configuration: {exc}", file=sys.stderr)
        return 2
    from condt import mlflow_names as names
    from condt.experiment import prepare, run
    from condt.tracking import tracking_uri

    try:
        prepared = prepare(cfg, track=not args.no_mlflow)
    except DatasetNotAvailable as exc:
        print(f"condt train: {exc}", file=sys.stderr)
        return 2
    print(f"condt train: {budget_line(prepared.config)}", file=sys.stderr, flush=True)
    result = run(prepared, progress=not args.json)
    run_id = prepared.run_id
    summary = result.summary() | {"mlflow_run_id": run_id, "mlflow_tracking_uri": tracking_uri()}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        last = result.evals[-1] if result.evals else None
        if last:
            print(f"eval: return {last[names.EVAL_RETURN]:.1f} ± {last[names.EVAL_RETURN_STD]:.1f} "
                  f"(normalised {last[names.EVAL_NORMALIZED]:.1f}) over {len(last['returns'])} episodes")
        print(f"time: train {result.train_seconds:.1f}s, eval {result.eval_seconds:.1f}s")
        if run_id:
            print(f"MLflow run {run_id} in {tracking_uri()} (experiment 'condt')")
        if result.checkpoint:
            print(f"checkpoint: {result.checkpoint}")
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    from condt.presets import preset_summary

    print(json.dumps(preset_summary(args.dataset, args.variant, args.fidelity), indent=2))
    return 0


def lazy_command(module: str, name: str) -> Callable[[argparse.Namespace], int]:
    """A command's ``func`` that imports its module only when the command runs."""

    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module), name)(args)

    return run


def build_parser(*extensions: Callable[[Any], None]) -> argparse.ArgumentParser:
    """The parser of the core's commands; each of `extensions` adds its own to the subparsers
    (the top floor adds `serve`, `demo` and `sweep`: `lab.cli`)."""
    from condt.config import FIDELITIES, VARIANTS

    parser = argparse.ArgumentParser(prog="condt", description="Contrastive Decision Transformers lab")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train and evaluate one (variant, dataset, seed)")
    p.add_argument("--variant", choices=VARIANTS)
    p.add_argument("--dataset")
    p.add_argument("--seed", type=int)
    p.add_argument("--fidelity", choices=FIDELITIES)
    p.add_argument("--device")
    p.add_argument("--steps", type=int, help="main-phase steps (train.steps)")
    p.add_argument("--pretrain-steps", type=int, help="train.pretrain_steps")
    p.add_argument("--eval-every", type=int)
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--config", help="a YAML/JSON file with RunConfig fields")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override any config field, e.g. --set train.lr=1e-4 (repeatable)")
    p.add_argument("--json", action="store_true", help="print a final summary object, no progress bar")
    p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("presets", help="print the resolved paper/reference config of a trial")
    p.add_argument("dataset")
    p.add_argument("--variant", default="condt", choices=VARIANTS)
    p.add_argument("--fidelity", default="paper", choices=FIDELITIES)
    p.set_defaults(func=cmd_presets)

    from condt.cli.data import add_data_commands

    add_data_commands(sub)
    for extend in extensions:
        extend(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)
