"""D4RL HDF5 files (``observations, actions, rewards, terminals, timeouts``) → `OfflineDataset`.

Episodes end where ``terminals | timeouts`` is true (and at the end of the file). Files without
``timeouts`` (old v0 files) are split every ``max_ep_len`` steps, as the reference loader does.
The observation after an episode's last step comes from ``next_observations`` when present.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from condt.data.catalog import DATASETS, get_spec
from condt.data.sources import OBS_ACT_DIMS, DataInputError
from condt.data.trajectories import OfflineDataset

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
ADROIT_PARTS = ("cloned", "expert", "human")


def resolve_import_name(name: str) -> tuple[str, str, int, tuple[float, float]]:
    """(env_name, env_id, max_ep_len, (ref_min, ref_max)) for a registry name or an Adroit part
    such as ``pen-cloned`` (the halves of the 75/25 mix)."""
    if name in DATASETS:
        spec = get_spec(name)
        if spec.domain == "atari":
            raise DataInputError(f"'{name}' is an Atari dataset: use `condt data import dqn-replay`")
        return spec.env_name, spec.env_id, spec.max_ep_len, (spec.ref_min_score, spec.ref_max_score)
    task, _, part = name.partition("-")
    if task in DATASETS and DATASETS[task].domain == "adroit" and part in ADROIT_PARTS:
        spec = get_spec(task)
        return task, spec.env_id, spec.max_ep_len, (spec.ref_min_score, spec.ref_max_score)
    gym_adroit = [n for n, s in DATASETS.items() if s.domain != "atari"]
    parts = [f"{t}-{p}" for t in ("pen", "hammer", "relocate") for p in ADROIT_PARTS]
    raise DataInputError(f"unknown dataset name '{name}' for a D4RL import; use one of "
                         f"{', '.join(gym_adroit)} or an Adroit part {', '.join(parts)}")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _read(f: h5py.File, key: str, path: Path) -> np.ndarray:
    try:
        return f[key][()]
    except (OSError, KeyError, ValueError) as e:
        raise DataInputError(f"{path}: cannot read '{key}' ({e}); the file is truncated or "
                             "corrupt, download it again") from e


def _check_finite(arr: np.ndarray, key: str, path: Path) -> None:
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DataInputError(f"{path}: '{key}' contains {int(bad.sum())} NaN/inf values "
                                 f"(first at row {row}); the file is corrupt")


def read_d4rl_hdf5(path: str | Path, name: str) -> OfflineDataset:
    """Read a D4RL HDF5 file as dataset `name` (a registry name, or e.g. ``pen-cloned``)."""
    path = Path(path)
    env_name, env_id, max_ep_len, (ref_min, ref_max) = resolve_import_name(name)
    if not path.is_file():
        raise DataInputError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataInputError(f"{path}: not a readable HDF5 file ({e}); it may be truncated or "
                             "corrupt, download it again") from e
    with f:
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
            raise DataInputError(f"{path}: missing D4RL keys {missing} (has {sorted(f.keys())}); "
                                 f"a D4RL file holds {', '.join(REQUIRED_KEYS)} and timeouts")
        arrays = {k: _read(f, k, path) for k in REQUIRED_KEYS}
        timeouts = _read(f, "timeouts", path) if "timeouts" in f else None
        next_obs = _read(f, "next_observations", path) if "next_observations" in f else None
    obs, act = arrays["observations"], arrays["actions"]
    rew = arrays["rewards"].reshape(-1) if arrays["rewards"].ndim == 2 else arrays["rewards"]
    term = arrays["terminals"].reshape(-1).astype(bool)
    n = len(obs)
    obs_dim, act_dim = OBS_ACT_DIMS[env_name]
    if obs.ndim != 2 or obs.shape[1] != obs_dim:
        raise DataInputError(f"{path}: 'observations' has shape {obs.shape}, expected "
                             f"(N, {obs_dim}) for {env_name}")
    if act.ndim != 2 or act.shape[1] != act_dim:
        raise DataInputError(f"{path}: 'actions' has shape {act.shape}, expected (N, {act_dim}) "
                             f"for {env_name}")
    if n == 0:
        raise DataInputError(f"{path}: the file holds no transitions")
    for key, arr in (("actions", act), ("rewards", rew), ("terminals", term),
                     ("timeouts", timeouts), ("next_observations", next_obs)):
        if arr is not None and len(arr) != n:
            raise DataInputError(f"{path}: '{key}' has {len(arr)} rows but 'observations' has {n}")
    if rew.ndim != 1:
        raise DataInputError(f"{path}: 'rewards' has shape {rew.shape}, expected (N,)")
    for key, arr in (("observations", obs), ("actions", act), ("rewards", rew),
                     ("next_observations", next_obs)):
        if arr is not None:
            _check_finite(arr, key, path)

    if timeouts is not None:
        ends = term | timeouts.reshape(-1).astype(bool)
        split = "terminals|timeouts"
    else:  # reference behaviour for files without timeouts: cut every max_ep_len steps too
        ends = term.copy()
        last_end = -1
        for i in np.flatnonzero(term).tolist() + [n]:  # cut long stretches between terminals
            cuts = np.arange(last_end + max_ep_len, i, max_ep_len)
            ends[cuts] = True
            last_end = i
        split = f"terminals|every {max_ep_len} steps (no timeouts key)"
    ends[-1] = True
    end_idx = np.flatnonzero(ends)
    starts = np.concatenate([[0], end_idx[:-1] + 1])
    lengths = end_idx - starts + 1
    final = next_obs[end_idx] if next_obs is not None else obs[end_idx]
    metadata: dict[str, Any] = {
        "generator": "d4rl-hdf5-import",
        "file": str(path.resolve()),
        "file_sha256": _sha256(path),
        "file_keys": sorted(arrays) + (["timeouts"] if timeouts is not None else []),
        "episode_split": split,
        "ref_min_score": ref_min,
        "ref_max_score": ref_max,
        "ref_scores_from": "d4rl-infos",
        "description": f"D4RL HDF5 {path.name} imported as {name}",
    }
    return OfflineDataset(
        name=name, env_id=env_id, observations=obs.astype(np.float32),
        actions=act.astype(np.float32), rewards=rew.astype(np.float32),
        episode_starts=starts, episode_lengths=lengths, source=f"d4rl:{path.name}",
        terminals=term, metadata=metadata, final_observations=final.astype(np.float32),
    )
