"""Datasets made on this machine when no real files exist (`condt data generate NAME`).

* gym locomotion: D4RL's recipe from the committed Stable-Baselines3 SAC behaviour policies
  (`generators.behaviour`; trained by `generators.sac`), or ARS learners trained on the spot
  (`generators.mujoco`, ``learner="ars"``);
* Atari: a scripted-skill / random behaviour mixture on ALE (`generators.atari`);
* Adroit: a labelled stand-in for the BC and expert halves of the 75/25 mix (`generators.adroit`).

`generate` makes the dataset, writes it to the Minari store and returns it. A dataset already
stored with the very same generation settings is returned as it is (pass ``force=True`` to
remake it); trained behaviour policies are cached separately, so remaking is cheaper too.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from condt.data import store
from condt.data.catalog import DatasetSpec
from condt.data.trajectories import OfflineDataset

DEFAULT_TRANSITIONS = {"gym": 1_000_000, "atari": 500_000}  # D4RL size; DT's 1 % of DQN-replay


def default_transitions(spec: DatasetSpec) -> int:
    """A dataset's size as its published counterpart has it (D4RL's gym sets: 1M, medium-expert
    2M, medium-replay its learner's own length; DT's 1 % of DQN-replay; the Adroit mix)."""
    from condt.data.catalog import D4RL_TRANSITIONS

    if spec.domain == "adroit":
        return 5000 * spec.max_ep_len  # 3750 + 1250 full-length episodes
    return D4RL_TRANSITIONS.get(spec.name, DEFAULT_TRANSITIONS[spec.domain])


def _generation_key(name: str, transitions: int, seed: int, budget: dict[str, Any]) -> str:
    raw = json.dumps({"name": name, "transitions": transitions, "seed": seed,
                      "budget": {k: budget[k] for k in sorted(budget)}}, sort_keys=True, default=str)
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


def generate(name: str, transitions: int | None = None, seed: int = 0, **budget: Any) -> OfflineDataset:
    """Generate dataset `name`, store it (``condt/generated/...``) and return it.

    `budget` knobs: ``progress`` (tqdm bars, default True), ``force`` (remake even if stored),
    ``workers`` (rollout processes, default 2); gym medium-replay from the stored SAC policies:
    ``replay_warmup`` ("d4rl", the default, or "learner"; `generators.behaviour`); gym and
    Adroit: ``ars_steps`` (ARS training budget in env steps) and ``action_noise``; Atari: see
    `generators.atari.generate_atari`.
    """
    from condt.data.registry import get_spec as registry_spec

    spec = registry_spec(name)
    progress = bool(budget.pop("progress", True))
    force = bool(budget.pop("force", False))
    learner = _learner(spec, budget)
    if learner == "sac":
        return _generate_sac(spec, transitions, seed, progress, force, budget)
    n = int(transitions) if transitions is not None else default_transitions(spec)
    if n <= 0:
        raise ValueError(f"transitions must be positive, got {n}")
    key = _generation_key(name, n, seed, {k: v for k, v in budget.items() if k != "workers"})
    dataset_id = store.dataset_id_for(name, "generated")
    if not force and store.exists(dataset_id):
        meta = store.read_metadata(dataset_id).get("condt", {})
        if meta.get("generation_key") == key:
            return store.load_minari(dataset_id, name=name)
    if spec.domain == "gym":
        from condt.data.generators.mujoco import generate_mujoco

        ds = generate_mujoco(spec, n, seed, progress=progress, **budget)
    elif spec.domain == "atari":
        from condt.data.generators.atari import generate_atari

        ds = generate_atari(spec, n, seed, progress=progress, **budget)
    else:
        from condt.data.generators.adroit import generate_adroit

        ds = generate_adroit(spec, n, seed, progress=progress, **budget)
    ds.metadata["generation_key"] = key
    ds.metadata["generation_budget"] = {k: v for k, v in budget.items()}
    ds.metadata["dataset_source"] = ds.source
    ds.metadata["minari_id"] = store.save_dataset(ds, dataset_id)
    return ds


LEARNERS = ("sac", "ars")


def _learner(spec: DatasetSpec, budget: dict[str, Any]) -> str | None:
    """A gym dataset's behaviour: the stored SAC policies where they exist (or ``learner="sac"``
    asks for them), else the ARS learner; None for the other domains."""
    learner = budget.pop("learner", None)
    if learner is not None and learner not in LEARNERS:
        raise ValueError(f"unknown learner {learner!r}; choose one of {', '.join(LEARNERS)}")
    if spec.domain != "gym":
        if learner == "sac":
            raise ValueError(f"{spec.name}: SAC behaviour policies exist for the gym datasets "
                             "only; leave the learner out")
        return None
    from condt.data.generators.mujoco import ARS_KNOBS

    ars_knobs = sorted(k for k in budget if k in ARS_KNOBS or k == "action_noise")
    if learner is None:
        from condt.data.generators.behaviour import has_policies

        learner = "ars" if ars_knobs or not has_policies(spec.env_name) else "sac"
    if learner == "sac" and ars_knobs:
        raise ValueError(f"{', '.join(ars_knobs)}: ARS settings, which the SAC behaviour "
                         "policies do not take; leave them out or choose the ARS learner")
    return learner


def _generate_sac(spec: DatasetSpec, transitions: int | None, seed: int, progress: bool,
                  force: bool, budget: dict[str, Any]) -> OfflineDataset:
    from condt.data.generators.behaviour import policy_path, to_generated

    unknown = sorted(set(budget) - {"workers", "replay_warmup"})
    if unknown:
        raise TypeError(f"unknown generator setting(s) {unknown} for SAC behaviour policies")
    if transitions is not None and int(transitions) <= 0:
        raise ValueError(f"transitions must be positive, got {transitions}")
    path = policy_path(spec.env_name)
    if not path.exists():
        raise ValueError(f"no stored SAC policies for {spec.env_name} ({path}); run "
                         f"`condt data train-policies {spec.env_name}` or use --learner ars")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    settings: dict[str, Any] = {"learner": "sac"}
    warmup = budget.get("replay_warmup")
    if spec.quality == "medium-replay":  # the only dataset the warm-up changes
        settings["replay_warmup"] = warmup or "d4rl"
    elif warmup is not None:
        raise ValueError(f"{spec.name}: replay_warmup shapes medium-replay only; leave it out")
    key = _generation_key(spec.name, transitions or 0, seed, {**settings, "policies": digest})
    dataset_id = store.dataset_id_for(spec.name, "generated")
    if not force and store.exists(dataset_id):
        if store.read_metadata(dataset_id).get("condt", {}).get("generation_key") == key:
            return store.load_minari(dataset_id, name=spec.name)
    ds = to_generated(spec, transitions, seed, progress=progress, workers=budget.get("workers"),
                      replay_warmup=settings.get("replay_warmup", "d4rl"))
    ds.metadata.update(generation_key=key, generation_budget=settings,
                       policies_sha256=digest, dataset_source=ds.source)
    ds.metadata["minari_id"] = store.save_dataset(ds, dataset_id)
    return ds


__all__ = ["generate", "default_transitions", "LEARNERS"]
