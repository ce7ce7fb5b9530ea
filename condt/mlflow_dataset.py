"""A trial's dataset as an MLflow dataset input: metadata only, no data copied.

MLflow's run table has a Dataset column and a dataset filter; both read the run's dataset
inputs (`MlflowClient.log_inputs`, what `mlflow.log_input` writes). Each trial logs one, in the
context ``training``:

* name: the registry name (``hopper-medium``);
* digest: 10 hex digits of an MD5 over the data itself (episode lengths, rewards, terminals,
  actions, and 10,000 observation rows at an even stride), so two trials on the same data show
  the same digest and a regenerated or re-imported dataset a different one;
* source: the Minari folder under ``$CONDT_HOME/datasets`` (MLflow's local source: its
  ``load()`` returns that path); a dataset combined from several Minari datasets names their
  common folder;
* schema: the arrays' shapes and dtypes;
* profile (shown in the dataset's panel): the Minari ids, the origin (``generated``,
  ``imported`` or ``minari``), the ``dataset_source`` tag, transitions, episodes, the environment
  and the return range.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from condt import mlflow_names as names
from condt.data.trajectories import OfflineDataset
from condt.paths import datasets_dir

CONTEXT = "training"
OBSERVATION_ROWS = 10_000  # observation rows the digest reads (all of the other arrays)
IMPORTED_PREFIXES = ("d4rl:", "dqn-replay:")


def digest(ds: OfflineDataset) -> str:
    """10 hex digits identifying the data (see the module docstring for what is read)."""
    h = hashlib.md5(usedforsecurity=False)
    for arr in (ds.episode_lengths, ds.rewards, ds.terminals, ds.actions):
        a = np.ascontiguousarray(arr)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    n = len(ds.observations)
    rows = np.ascontiguousarray(ds.observations[:: max(1, n // OBSERVATION_ROWS)])
    h.update(f"{ds.observations.dtype}{ds.observations.shape}".encode())
    h.update(rows.tobytes())
    return h.hexdigest()[:10]


def origin(ds: OfflineDataset) -> str:
    """Where the data came from: ``generated`` here, ``imported`` (D4RL, DQN-replay) or an
    official ``minari`` dataset; ``unknown`` for a dataset handed in directly."""
    kind = ds.metadata.get("resolved_from")
    if kind == "minari" or ds.source.startswith("minari:"):
        return "minari"
    if ds.source.startswith("generated:"):
        return "generated"
    if kind == "imported" or ds.source.startswith(IMPORTED_PREFIXES):
        return "imported"
    return str(kind) if kind else "unknown"


def minari_ids(ds: OfflineDataset) -> list[str]:
    ids = ds.metadata.get("resolved_ids") or ([ds.metadata["minari_id"]] if "minari_id" in ds.metadata
                                               else [])
    return [str(i) for i in ids]


def profile(ds: OfflineDataset) -> dict[str, Any]:
    returns = ds.episode_returns
    return {"minari_ids": minari_ids(ds), "origin": origin(ds), "dataset_source": ds.source,
            "transitions": int(ds.num_transitions), "episodes": int(ds.num_episodes),
            "env_id": ds.env_id, "return_min": round(float(returns.min()), 3),
            "return_mean": round(float(returns.mean()), 3), "return_max": round(float(returns.max()), 3)}


def _source_uri(ds: OfflineDataset) -> str:
    ids = minari_ids(ds)
    root = datasets_dir()
    if not ids:
        return root.as_uri()
    common = Path(os.path.commonpath([str(root / i) for i in ids])) if len(ids) > 1 else root / ids[0]
    return common.as_uri()


def _schema(ds: OfflineDataset):
    from mlflow.types.schema import Schema, TensorSpec

    def spec(name: str, arr: np.ndarray) -> TensorSpec:
        return TensorSpec(arr.dtype, (-1, *arr.shape[1:]), name)

    return Schema([spec("observations", ds.observations), spec("actions", ds.actions),
                   spec("rewards", ds.rewards), spec("terminals", ds.terminals)])


def mlflow_dataset(ds: OfflineDataset):
    """The MLflow `Dataset` describing `ds` (a `MetaDataset` with a profile)."""
    from mlflow.data.dataset_source_registry import get_registered_sources
    from mlflow.data.meta_dataset import MetaDataset

    class ProfiledMetaDataset(MetaDataset):
        def __init__(self, *args, profile: dict[str, Any], **kwargs) -> None:
            self._profile = profile
            super().__init__(*args, **kwargs)

        @property
        def profile(self) -> dict[str, Any]:
            return self._profile

        def to_dict(self) -> dict[str, str]:
            return {**super().to_dict(), "profile": json.dumps(self._profile)}

    # MLflow's source for local paths (`file://`), registered under this name for each artifact
    # scheme (so `resolve_dataset_source` finds two and warns)
    local = next(s for s in get_registered_sources() if s.__name__ == "LocalArtifactDatasetSource")
    return ProfiledMetaDataset(local(_source_uri(ds)), name=ds.name,
                               digest=digest(ds), schema=_schema(ds), profile=profile(ds))


def log_dataset(client, run_id: str, ds: OfflineDataset) -> None:
    """Log `ds` as the run's training input (what `mlflow.log_input(..., context="training")` does)."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    # the entity from the dataset's public dict (name, digest, source, source_type, schema,
    # profile), as `mlflow.log_input` makes it
    fields = mlflow_dataset(ds).to_dict()
    entity = Dataset(name=fields["name"], digest=fields["digest"], source_type=fields["source_type"],
                     source=fields["source"], schema=fields.get("schema"), profile=fields.get("profile"))
    tags = [InputTag(names.MLFLOW_DATASET_CONTEXT, CONTEXT)]
    client.log_inputs(run_id, datasets=[DatasetInput(entity, tags=tags)])
