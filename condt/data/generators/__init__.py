"""Datasets made on this machine when no real files exist (`condt data generate NAME`).

* gym locomotion: ARS learners on gymnasium ``*-v5``, D4RL recipe (`generators.mujoco`);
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
    if spec.domain == "adroit":
        return 5000 * spec.max_ep_len  # 3750 + 1250 full-length episodes
    return DEFAULT_TRANSITIONS[spec.domain]


def _generation_key(name: str, transitions: int, seed: int, budget: dict[str, Any]) -> str:
    raw = json.dumps({"name": name, "transitions": transitions, "seed": seed,
                      "budget": {k: budget[k] for k in sorted(budget)}}, sort_keys=True, default=str)
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


def generate(name: str, transitions: int | None = None, seed: int = 0, **budget: Any) -> OfflineDataset:
    """Generate dataset `name`, store it (``condt/generated/...``) and return it.

    `budget` knobs: ``progress`` (tqdm bars, default True), ``force`` (remake even if stored),
    ``workers`` (rollout processes, default 2); gym and Adroit: ``ars_steps`` (ARS training
    budget in env steps) and ``action_noise``; Atari: see `generators.atari.generate_atari`.
    """
    from condt.data.registry import get_spec as registry_spec

    spec = registry_spec(name)
    progress = bool(budget.pop("progress", True))
    force = bool(budget.pop("force", False))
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


__all__ = ["generate", "default_transitions"]
