"""``condt data ...``: list, info, download, import (d4rl, dqn-replay), generate, train-policies.

`add_data_commands(subparsers)` registers them on the main CLI's subparsers; every command's
``func`` takes the parsed args and returns an exit code: 0 ok, 1 dataset not available, 2 bad
input (unknown name or game, truncated/corrupt file, wrong shapes, NaNs). Bad input never leaves
anything in the store: readers validate everything before `save_dataset`, which writes atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from condt.data.catalog import DATASETS


def _err(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)


def _fmt(x: Any, nd: int = 1) -> str:
    return "-" if x is None else f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def cmd_list(args: argparse.Namespace) -> int:
    from condt.data.registry import available_datasets

    rows = available_datasets()
    if getattr(args, "json", False):
        print(json.dumps(rows, indent=2))
        return 0
    head = f"{'name':<26} {'avail':<5} {'source':<44} {'episodes':>8} {'steps':>9} " \
           f"{'mean':>9} {'min':>9} {'max':>9} {'norm':>6} {'D4RL':>5}"
    print(head)
    print("-" * len(head))
    for r in rows:
        lv = r.get("d4rl") or {}
        print(f"{r['name']:<26} {'yes' if r['available'] else 'no':<5} {r['source'][:44]:<44} "
              f"{r['episodes']:>8} {r['transitions']:>9} {_fmt(r['return_mean']):>9} "
              f"{_fmt(r['return_min']):>9} {_fmt(r['return_max']):>9} "
              f"{_fmt(lv.get('normalised')):>6} {_fmt(lv.get('d4rl_normalised')):>5}")
    print("\nnorm: the mean return normalised with D4RL's reference scores (x100); D4RL: the same "
          "for D4RL's own dataset of that name.")
    missing = [r["name"] for r in rows if not r["available"]]
    if missing:
        print(f"\n{len(missing)} not available; `condt data info NAME` says how to get each.")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from condt.data import registry, store

    try:
        spec = registry.get_spec(args.name)
    except KeyError as e:
        _err(str(e))
        return 2
    print(f"{spec.name}: {spec.domain} / {spec.quality}, env {spec.env_id} "
          f"(max_ep_len {spec.max_ep_len}), ref scores {spec.ref_min_score} .. {spec.ref_max_score}")
    print("resolution order:")
    res = registry.resolve(spec.name)
    for kind, what in registry.candidates(spec.name):
        print(f"  {kind:<9} {what}")
    if res is None:
        print()
        print(registry.not_available_message(spec.name))
        return 1
    row = registry.describe(spec.name)
    print(f"using: {row['source']}  ({', '.join(res.ids)})")
    print(f"episodes {row['episodes']}, transitions {row['transitions']}, return mean "
          f"{_fmt(row['return_mean'])} min {_fmt(row['return_min'])} max {_fmt(row['return_max'])}")
    lv = row.get("d4rl")
    if lv and "normalised" in lv:
        verdict = "within" if lv["within"] else "NOT within"
        print(f"normalised mean {lv['normalised']:.1f}; D4RL's {spec.name}-v2: "
              f"{lv['d4rl_normalised']:.1f} ({lv['d4rl_transitions']:,} transitions): {verdict} "
              f"20 % of it")
    for i in res.ids:
        meta = store.read_metadata(i)
        ours = meta.get("condt", {})
        print(f"\n[{i}]  {store.dataset_path(i)}")
        for key in ("generator", "seed", "policy_returns", "ref_min_score", "ref_max_score",
                    "ref_scores_from", "file", "directory", "description", "stand_in"):
            value = ours.get(key, meta.get(key))
            if value is not None:
                print(f"  {key}: {value}")
        behaviour = ours.get("behaviour", {})
        for key in ("learner", "train_seed", "trained_steps", "train_cpu_s", "medium", "expert",
                    "train_steps", "train_seconds", "medium_fraction_of_expert", "mixture"):
            if key in behaviour:
                value = behaviour[key]
                if isinstance(value, dict) and "step" in value:  # a chosen SAC snapshot
                    value = f"step {value['step']}, evaluated return {value['return']:.1f}"
                print(f"  behaviour.{key}: {value}")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    """Official Minari datasets of NAME into the store: 2 bad/undownloadable name, 1 no network."""
    from condt.data import download, registry
    from condt.paths import datasets_dir

    t0 = time.perf_counter()
    try:
        ids = download.download(args.name, progress=not args.quiet, force=args.force,
                                timeout=args.timeout, lift_hf_offline=True)
    except (registry.UnknownDatasetName, download.NotDownloadable) as e:
        _err(str(e))
        return 2
    except download.DownloadError as e:
        _err(str(e))
        return 1
    res = registry.resolve(args.name)
    using = f"; {args.name} now resolves to {registry.source_tag(res)}" if res else ""
    print(f"in the store: {', '.join(ids)} (under {datasets_dir()}){using} "
          f"[{time.perf_counter() - t0:.1f} s]")
    return 0


def _save(ds: Any) -> str:
    from condt.data.store import save_dataset

    t0 = time.perf_counter()
    dataset_id = save_dataset(ds)
    s = ds.summary()
    print(f"stored {s['name']} as {dataset_id}: {s['episodes']} episodes, {s['transitions']} "
          f"transitions, return mean {s['return_mean']:.1f} (min {s['return_min']:.1f}, max "
          f"{s['return_max']:.1f}); source {s['source']} [{time.perf_counter() - t0:.1f} s to write]")
    return dataset_id


def _import(read: Callable[[], Any]) -> int:
    """Run a reader; bad input → its message and exit 2, with nothing written."""
    from condt.data.sources import DataInputError

    try:
        ds = read()
    except DataInputError as e:
        _err(str(e))
        return 2
    _save(ds)
    return 0


def cmd_import_d4rl(args: argparse.Namespace) -> int:
    from condt.data.sources.d4rl import read_d4rl_hdf5

    return _import(lambda: read_d4rl_hdf5(args.file, args.name))


def cmd_import_dqn(args: argparse.Namespace) -> int:
    from condt.data.sources.dqn_replay import read_dqn_replay

    return _import(lambda: read_dqn_replay(
        args.dir, args.game, transitions=args.transitions, seed=args.seed,
        trajectories_per_buffer=args.trajectories_per_buffer, num_buffers=args.buffers,
        run=args.run, progress=not args.quiet))


def cmd_generate(args: argparse.Namespace) -> int:
    from condt.data.generators import generate
    from condt.data.registry import UnknownDatasetName

    budget: dict[str, Any] = {"progress": not args.quiet, "force": args.force}
    if args.workers is not None:
        budget["workers"] = args.workers
    if args.ars_steps is not None:
        budget["ars_steps"] = args.ars_steps
    if args.learner is not None:
        budget["learner"] = args.learner
    if args.replay_warmup is not None:
        budget["replay_warmup"] = args.replay_warmup
    t0 = time.perf_counter()
    try:
        ds = generate(args.name, transitions=args.transitions, seed=args.seed, **budget)
    except (UnknownDatasetName, ValueError, FileNotFoundError) as e:
        _err(str(e))
        return 2
    s = ds.summary()
    returns = ds.metadata.get("policy_returns", {})
    print(f"{s['name']}: {s['episodes']} episodes, {s['transitions']} transitions, return mean "
          f"{s['return_mean']:.1f} (min {s['return_min']:.1f}, max {s['return_max']:.1f}); "
          f"policies {json.dumps(returns)}; stored as {ds.metadata.get('minari_id')} "
          f"[{time.perf_counter() - t0:.1f} s]")
    return 0


def cmd_train_policies(args: argparse.Namespace) -> int:
    """Train (or go on training) the SAC learner of one env, then choose and store its policies."""
    from condt.data.generators import behaviour

    workdir = args.workdir
    if not args.export_only:
        try:
            from condt.data.generators import sac
        except ImportError as e:
            _err(f"training needs Stable-Baselines3 ({e}); install the project's `policies` "
                 "extra (pip install -e '.[policies]')")
            return 2
        plan = sac.TrainPlan(env=args.env, steps=args.steps, seed=args.seed)
        workdir = sac.train(plan, workdir=workdir, progress=not args.quiet)
    elif workdir is None:
        from condt.data.generators.sac import default_workdir

        workdir = default_workdir(args.env, args.seed)
    try:
        meta = behaviour.export_policies(args.env, workdir, progress=not args.quiet)
    except (OSError, ValueError) as e:
        _err(f"cannot export policies from {workdir}: {e}")
        return 2
    print(f"{args.env}: medium = step {meta['medium']['step']} (return "
          f"{meta['medium']['return']:.0f}, D4RL's medium level {meta['medium']['target']:.0f}), "
          f"expert = step {meta['expert']['step']} (return {meta['expert']['return']:.0f}) after "
          f"{meta['trained_steps']} steps; stored in {behaviour.policy_path(args.env)}")
    return 0


def add_data_commands(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``data list|info|import|generate`` on the main CLI's subparsers."""
    names = ", ".join(DATASETS)
    data = subparsers.add_parser("data", help="offline datasets: list, inspect, import, generate",
                                 description=f"The paper's 16 datasets: {names}.")
    sub = data.add_subparsers(dest="data_command", required=True)

    p = sub.add_parser("list", help="every dataset name, whether it is available and its source")
    p.add_argument("--json", action="store_true", help="machine-readable rows")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("info", help="one dataset in detail (sources, provenance, statistics)")
    p.add_argument("name", metavar="NAME")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("download", help="fetch the official Minari datasets of NAME (network needed)")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--force", action="store_true", help="download again even if stored")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="seconds the remote gets to answer before giving up (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_download)

    imp = sub.add_parser("import", help="import real data files into the store")
    isub = imp.add_subparsers(dest="import_format", required=True)
    p = isub.add_parser("d4rl", help="a D4RL HDF5 file (observations, actions, rewards, "
                                     "terminals, timeouts)")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--name", required=True, metavar="NAME",
                   help="registry name (e.g. hopper-medium-replay) or an Adroit half "
                        "(pen-cloned, pen-expert)")
    p.set_defaults(func=cmd_import_d4rl)
    p = isub.add_parser("dqn-replay", help="DQN-replay checkpoints in the dopamine layout")
    p.add_argument("dir", metavar="DIR", help="replay_logs folder (or one holding <Game>/1/replay_logs)")
    p.add_argument("--game", required=True, help="breakout, qbert, pong or seaquest")
    p.add_argument("--transitions", type=int, default=500_000, help="about 1%% of the data (500k)")
    p.add_argument("--seed", type=int, default=0, help="which checkpoints are visited")
    p.add_argument("--trajectories-per-buffer", type=int, default=10)
    p.add_argument("--buffers", type=int, default=50, help="use the last N checkpoints")
    p.add_argument("--run", type=int, default=1, help="DQN run folder (DT uses 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import_dqn)

    p = sub.add_parser("generate", help="make a dataset here (ARS / Atari mixture / Adroit stand-in)")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--transitions", type=int, default=None,
                   help="size (default: 1M gym, 500k Atari, 5000 episodes Adroit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ars-steps", type=int, default=None,
                   help="ARS training budget in env steps (gym/Adroit; smaller = faster, weaker)")
    p.add_argument("--learner", choices=["sac", "ars"], default=None,
                   help="gym behaviour: the stored SAC policies (default where they exist) or an "
                        "ARS learner trained here")
    p.add_argument("--replay-warmup", choices=["d4rl", "learner"], default=None,
                   help="SAC medium-replay: its uniform-random warm-up as D4RL's learner had it "
                        "(1,000 steps, the default) or all of ours (10,000)")
    p.add_argument("--workers", type=int, default=None, help="rollout processes (default 2)")
    p.add_argument("--force", action="store_true", help="remake even if stored with these settings")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("train-policies", help="train the SAC behaviour policies of one gym env "
                                              "(hours; resumable) and store them")
    p.add_argument("env", choices=["hopper", "halfcheetah", "walker2d"])
    p.add_argument("--steps", type=int, default=1_000_000, help="environment steps in all (D4RL: 1M)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", type=Path, default=None,
                   help="training state, snapshots and log (default ~/.cache/condt/sac/ENV-seedS); "
                        "a second call goes on from there")
    p.add_argument("--export-only", action="store_true",
                   help="no training: choose medium and expert from the work folder and store them")
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_train_policies)
    return data

