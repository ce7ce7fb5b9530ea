"""The Minari store under ``$CONDT_HOME/datasets``: write an `OfflineDataset`, read any dataset back.

Writing uses Minari's jax-free path (`EpisodeBuffer` + `create_dataset_from_buffers`), so everything
we store loads with plain ``minari.load_dataset``. A write is atomic: the dataset is built under a
hidden staging root (``datasets/.staging/<uuid>``, which Minari never lists) with its final id and
then renamed into place; a failed write leaves nothing behind, and a replaced dataset is swapped in
one rename.

Reading goes straight to the HDF5 file (one pass, `read_direct` into preallocated flat arrays), so
a 1M-step dataset loads in about a second; other Minari formats and JPEG-encoded images fall back
to Minari's own episode iterator. Our own provenance lives in the ``condt`` key of the dataset's
``metadata.json``.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np

from condt.data.catalog import DATASETS, get_spec
from condt.data.trajectories import OfflineDataset
from condt.paths import condt_home, datasets_dir
from condt.settings import scoped_environment

CONDT_NAMESPACE = "condt"
ORIGINS = ("imported", "generated")
AUTHOR = "ConDT Lab"
CODE_PERMALINK = "condt/data (ConDT Lab)"
METADATA_FILE = "metadata.json"
MAIN_FILE = "main_data.hdf5"


class StoreError(RuntimeError):
    """A dataset in the store is unreadable or inconsistent."""


# -- ids ---------------------------------------------------------------------------------------
def dataset_id_for(name: str, origin: str) -> str:
    """Our Minari id for a registry name (or an Adroit part such as ``pen-cloned``).

    ``condt/<origin>/<env>/<quality>-v0``, e.g. ``condt/generated/hopper/medium-replay-v0``.
    """
    if origin not in ORIGINS:
        raise ValueError(f"origin must be one of {ORIGINS}, got {origin!r}")
    if name in DATASETS:
        spec = get_spec(name)
        env_name, quality = spec.env_name, spec.quality
    else:  # an Adroit source part: "<task>-<cloned|expert>"
        env_name, _, quality = name.partition("-")
        if not quality:
            raise ValueError(f"cannot derive a store id for {name!r}")
    return f"{CONDT_NAMESPACE}/{origin}/{env_name}/{quality}-v0"


def dataset_path(dataset_id: str) -> Path:
    return datasets_dir() / dataset_id


def exists(dataset_id: str) -> bool:
    return (dataset_path(dataset_id) / "data" / METADATA_FILE).is_file()


def find_versions(prefix: str) -> list[str]:
    """Local ids ``<prefix>-vN`` (e.g. ``mujoco/hopper/medium``), newest version first."""
    parent = dataset_path(prefix).parent
    stem = Path(prefix).name
    if not parent.is_dir():
        return []
    found = []
    for d in parent.iterdir():
        head, sep, ver = d.name.rpartition("-v")
        if sep and head == stem and ver.isdigit() and (d / "data" / METADATA_FILE).is_file():
            found.append((int(ver), f"{Path(prefix).parent.as_posix()}/{d.name}".lstrip("./")))
    return [i for _, i in sorted(found, reverse=True)]


def read_metadata(dataset_id: str) -> dict[str, Any]:
    path = dataset_path(dataset_id) / "data" / METADATA_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no Minari dataset {dataset_id!r} at {path.parent}") from None
    except (OSError, json.JSONDecodeError) as e:
        raise StoreError(f"{path}: unreadable dataset metadata ({e}); delete "
                         f"{path.parent.parent} and import or generate it again") from e


# -- writing -----------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _spaces(ds: OfflineDataset) -> tuple[gym.Space, gym.Space]:
    obs = ds.observations
    if obs.dtype == np.uint8:
        obs_space: gym.Space = gym.spaces.Box(0, 255, obs.shape[1:], np.uint8)
    else:
        obs_space = gym.spaces.Box(-np.inf, np.inf, obs.shape[1:], np.float32)
    if ds.discrete:
        act_space: gym.Space = gym.spaces.Discrete(ds.act_dim)
    else:
        low = float(ds.metadata.get("action_low", -1.0))
        high = float(ds.metadata.get("action_high", 1.0))
        act_space = gym.spaces.Box(low, high, ds.actions.shape[1:], np.float32)
    return obs_space, act_space


def _env_spec(env_id: str, env_kwargs: dict[str, Any]) -> gym.envs.registration.EnvSpec | None:
    """The gymnasium spec to record (kwargs such as Pen's max_episode_steps=100 applied)."""
    import dataclasses

    from condt.envs import register_envs

    register_envs(env_id)
    try:
        spec = gym.spec(env_id)
    except gym.error.Error:
        return None
    kwargs = dict(env_kwargs)
    max_steps = kwargs.pop("max_episode_steps", spec.max_episode_steps)
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **kwargs}, max_episode_steps=max_steps)


def _episode_buffers(ds: OfflineDataset) -> Iterator[Any]:
    """One `EpisodeBuffer` per episode, lazily (Minari iterates; nothing is held twice)."""
    from minari.data_collector import EpisodeBuffer

    ends = ds.episode_starts + ds.episode_lengths
    seeds = ds.metadata.get("episode_seeds")
    for i, (s, e) in enumerate(zip(ds.episode_starts, ends, strict=True)):
        final = (ds.final_observations[i] if ds.final_observations is not None
                 else ds.observations[e - 1])  # no true next state: repeat the last one
        obs = np.concatenate([ds.observations[s:e], final[None]], axis=0)
        term = ds.terminals[s:e].astype(bool)
        trunc = np.zeros(e - s, dtype=bool)
        trunc[-1] = not term[-1]
        yield EpisodeBuffer(
            id=i, seed=None if seeds is None else int(seeds[i]), observations=obs,
            actions=ds.actions[s:e], rewards=ds.rewards[s:e].astype(np.float32),
            terminations=term, truncations=trunc,
        )


def dataset_metadata(ds: OfflineDataset) -> dict[str, Any]:
    """The ``condt`` provenance block stored with a dataset (JSON-safe)."""
    meta = {k: v for k, v in ds.metadata.items() if k not in ("episode_seeds",)}
    meta.update(name=ds.name, source=ds.source, env_id=ds.env_id, frame_stack=ds.frame_stack,
                summary=ds.summary())
    if ds.discrete:
        meta["num_actions"] = ds.act_dim
    return _jsonable(meta)


def _minari_root(path: Path) -> contextlib.AbstractContextManager[None]:
    """Minari's store at `path` for the duration."""
    return scoped_environment(MINARI_DATASETS_PATH=str(path))


def _ensure_namespaces(root: Path, dataset_id: str) -> None:
    """Write Minari's ``namespace_metadata.json`` at every namespace level that lacks one."""
    parts = dataset_id.split("/")[:-1]
    for i in range(1, len(parts) + 1):
        d = root.joinpath(*parts[:i])
        d.mkdir(parents=True, exist_ok=True)
        f = d / "namespace_metadata.json"
        if not f.exists():
            f.write_text("{}")


def save_dataset(ds: OfflineDataset, dataset_id: str | None = None) -> str:
    """Write `ds` to the Minari store and return its id; replaces an existing one atomically.

    The id defaults to `dataset_id_for(ds.name, origin)` with origin ``generated`` for sources
    tagged ``generated:...`` and ``imported`` otherwise.
    """
    import minari

    if dataset_id is None:
        origin = "generated" if ds.source.startswith("generated:") else "imported"
        dataset_id = dataset_id_for(ds.name, origin)
    root = datasets_dir()
    staging = root / ".staging" / uuid.uuid4().hex
    staging.mkdir(parents=True)
    final = root / dataset_id
    try:
        spec_kwargs = DATASETS[ds.name].env_kwargs if ds.name in DATASETS else {}
        env_spec = _env_spec(ds.env_id, ds.metadata.get("env_kwargs", spec_kwargs))
        obs_space, act_space = _spaces(ds)
        ref_min = ds.metadata.get("ref_min_score")
        ref_max = ds.metadata.get("ref_max_score")
        with _minari_root(staging), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Minari warns about every optional field left empty
            created = minari.create_dataset_from_buffers(
                dataset_id, _episode_buffers(ds), env=None, eval_env=None,
                observation_space=obs_space, action_space=act_space,
                algorithm_name=str(ds.metadata.get("generator", ds.source)), author=AUTHOR,
                code_permalink=CODE_PERMALINK, description=ds.metadata.get("description", ds.source),
                data_format="hdf5", jpeg_encoding=False,  # frames stay lossless
            )
            extra: dict[str, Any] = {"condt": dataset_metadata(ds)}
            if ref_min is not None and ref_max is not None:
                extra.update(ref_min_score=float(ref_min), ref_max_score=float(ref_max),
                             num_episodes_average_score=0)
            if env_spec is not None:
                extra.update(env_spec=env_spec.to_json(), eval_env_spec=env_spec.to_json())
            _write_extra_metadata(Path(created.storage.data_path), extra)
        _ensure_namespaces(root, dataset_id)
        swap_into_place(root, staging / dataset_id, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    invalidate_cache(dataset_id)
    return dataset_id


def swap_into_place(root: Path, staged: Path, final: Path) -> None:
    """Rename a finished dataset folder from staging to `final`; a dataset already there is moved
    aside first and deleted only after the new one is in place."""
    final.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if final.exists():
        old = root / ".staging" / f"old-{uuid.uuid4().hex}"
        final.rename(old)
    staged.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _write_extra_metadata(data_path: Path, extra: dict[str, Any]) -> None:
    """Add keys Minari's `update_metadata` refuses (env specs) to a dataset still in staging."""
    f = data_path / METADATA_FILE
    meta = json.loads(f.read_text())
    meta.update(extra)
    f.write_text(json.dumps(meta))


# -- reading -----------------------------------------------------------------------------------
_CACHE: dict[str, tuple[tuple[float, int], OfflineDataset]] = {}


def _stamp(dataset_id: str) -> tuple[float, int]:
    data = dataset_path(dataset_id) / "data"
    files = [p for p in data.rglob("*") if p.is_file()]
    return (max((p.stat().st_mtime for p in files), default=0.0), sum(p.stat().st_size for p in files))


def invalidate_cache(dataset_id: str | None = None) -> None:
    if dataset_id is None:
        _CACHE.clear()
    else:
        _CACHE.pop(dataset_id, None)


def _env_id(meta: dict[str, Any]) -> str:
    for key in ("env_spec", "eval_env_spec"):
        raw = meta.get(key)
        if isinstance(raw, str):
            with contextlib.suppress(json.JSONDecodeError):
                return str(json.loads(raw).get("id", ""))
    return ""


def _read_rows(file_id: Any, path: bytes, out: np.ndarray, start: int = 0) -> None:
    """Rows [start, start + len(out)) of an HDF5 dataset straight into `out` (low-level h5py:
    ~4x less overhead per episode than the high-level API; HDF5 converts the dtype)."""
    d = h5py.h5d.open(file_id, path)
    fspace = d.get_space()
    count = (len(out), *fspace.shape[1:])
    fspace.select_hyperslab((start,) + (0,) * (len(count) - 1), count)
    d.read(h5py.h5s.create_simple(count), fspace, out)


def _read_hdf5(path: Path, total_episodes: int) -> dict[str, Any]:
    """Flat arrays from a Minari HDF5 file: one pass over the episode groups, no per-step Python."""
    with h5py.File(path, "r") as f:
        names = [f"episode_{i}" for i in range(total_episodes)]
        rows = lambda nm, key: h5py.h5d.open(f.id, f"{nm}/{key}".encode()).shape[0]  # noqa: E731
        lengths = np.array([rows(nm, "rewards") for nm in names], dtype=np.int64)
        names = [n for n, t in zip(names, lengths, strict=True) if t > 0]
        lengths = lengths[lengths > 0]
        n = int(lengths.sum())
        g0 = f[names[0]]
        for key in ("observations", "actions"):
            if not isinstance(g0[key], h5py.Dataset):
                raise StoreError(f"{path}: '{key}' is a nested (Dict/Tuple) space; only flat Box "
                                 "or Discrete spaces are supported")
        obs_shape = g0["observations"].shape[1:]
        obs_dtype = np.uint8 if g0["observations"].dtype == np.uint8 else np.float32
        act = g0["actions"]
        act_dtype = np.int64 if np.issubdtype(act.dtype, np.integer) else np.float32
        out = {
            "observations": np.empty((n, *obs_shape), dtype=obs_dtype),
            "final_observations": np.empty((len(names), *obs_shape), dtype=obs_dtype),
            "actions": np.empty((n, *act.shape[1:]), dtype=act_dtype),
            "rewards": np.empty(n, dtype=np.float32),
            "terminals": np.empty(n, dtype=bool),
            "episode_lengths": lengths,
            "seeds": [f[nm].attrs.get("seed") for nm in names],
        }
        fid, s = f.id, 0
        for i, (nm, t) in enumerate(zip(names, lengths.tolist(), strict=True)):
            e = s + t
            key = nm.encode() + b"/"
            n_obs = rows(nm, "observations")
            if n_obs < t:
                raise StoreError(f"{path}: episode {i} has {n_obs} observations for {t} steps")
            _read_rows(fid, key + b"observations", out["observations"][s:e])
            _read_rows(fid, key + b"observations", out["final_observations"][i:i + 1],
                       start=min(t, n_obs - 1))
            _read_rows(fid, key + b"actions", out["actions"][s:e])
            _read_rows(fid, key + b"rewards", out["rewards"][s:e])
            _read_rows(fid, key + b"terminations", out["terminals"][s:e])
            s = e
    return out


# The arrays `_read_hdf5` gives, kept as uncompressed .npy files under
# ``$CONDT_HOME/cache/datasets/<id>`` and memory-mapped on the next load: a trial that starts in
# a fresh process reads hopper-medium's million steps in milliseconds rather than seconds (one
# HDF5 read per episode, each with its own overhead), and the trials of one node share the pages
# through the OS's page cache. Stamped with the dataset files' size and mtime, like `_CACHE`:
# a dataset written again is read again. Copy-on-write maps: a write stays private to the process.
_FLAT_KEYS = ("observations", "final_observations", "actions", "rewards", "terminals", "episode_lengths")


def flat_cache_dir(dataset_id: str) -> Path:
    return condt_home() / "cache" / "datasets" / dataset_id


def _flat_load(dataset_id: str, stamp: tuple[float, int]) -> dict[str, Any] | None:
    d = flat_cache_dir(dataset_id)
    try:
        meta = json.loads((d / "stamp.json").read_text())
        if tuple(meta["stamp"]) != tuple(stamp):
            return None
        out: dict[str, Any] = {k: np.load(d / f"{k}.npy", mmap_mode="c") for k in _FLAT_KEYS}
    except (OSError, ValueError, KeyError):
        return None
    out["seeds"] = meta.get("seeds") or [None] * len(out["episode_lengths"])
    return out


def _flat_save(dataset_id: str, stamp: tuple[float, int], arrays: dict[str, Any]) -> None:
    """Write the cache beside, then swap it in; a failure (a full disk, a read-only home, another
    process that got there first) leaves the next load to read the HDF5 file again."""
    final = flat_cache_dir(dataset_id)
    staged = final.with_name(f".{final.name}.{uuid.uuid4().hex[:8]}")
    try:
        staged.mkdir(parents=True)
        for k in _FLAT_KEYS:
            np.save(staged / f"{k}.npy", arrays[k])
        seeds = [None if s is None else int(s) for s in arrays["seeds"]]
        (staged / "stamp.json").write_text(json.dumps({"stamp": list(stamp), "seeds": seeds}))
        if final.exists():
            shutil.rmtree(final, ignore_errors=True)
        staged.rename(final)
    except OSError:
        pass
    finally:
        shutil.rmtree(staged, ignore_errors=True)


def _read_iterated(dataset_id: str) -> dict[str, Any]:
    """Fallback for arrow/parquet or JPEG-encoded images: Minari's own decoder."""
    import minari

    with _minari_root(datasets_dir()):
        md = minari.load_dataset(dataset_id)
    eps = [ep for ep in md.iterate_episodes() if len(ep.rewards) > 0]
    if not eps or not all(isinstance(ep.observations, np.ndarray) for ep in eps):
        raise StoreError(f"{dataset_id}: only flat Box/Discrete datasets with episodes are supported")
    obs = np.concatenate([ep.observations[:-1] for ep in eps])
    return {
        "observations": obs if obs.dtype == np.uint8 else obs.astype(np.float32),
        "final_observations": np.stack([ep.observations[-1] for ep in eps]).astype(obs.dtype),
        "actions": np.concatenate([ep.actions for ep in eps]),
        "rewards": np.concatenate([ep.rewards for ep in eps]).astype(np.float32),
        "terminals": np.concatenate([ep.terminations for ep in eps]).astype(bool),
        "episode_lengths": np.array([len(ep.rewards) for ep in eps], dtype=np.int64),
        "seeds": [None] * len(eps),
    }


def load_minari(dataset_id: str, name: str | None = None, cache: bool = True) -> OfflineDataset:
    """Read a local Minari dataset (ours or an official one) into an `OfflineDataset`.

    `name` overrides the dataset's registry name. Datasets written by us keep their ``source``
    tag; any other dataset is tagged ``minari:<id>``. Results are cached in-process, keyed on the
    files' size and mtime, so repeated loads are free; the arrays are shared with the cache, so
    do not modify them in place (``cache=False`` gives a private copy).
    """
    stamp = _stamp(dataset_id) if cache else None
    hit = _CACHE.get(dataset_id) if cache else None
    if hit is not None and hit[0] == stamp:
        return _view(hit[1], name)
    meta = read_metadata(dataset_id)
    data_path = dataset_path(dataset_id) / "data"
    if meta.get("total_episodes", 0) == 0:
        raise StoreError(f"{data_path}: dataset {dataset_id!r} holds no episodes")
    try:
        flat = meta.get("data_format") == "hdf5" and not (
            meta.get("jpeg_encoding", True) and _is_image_space(meta))
        arrays = _flat_load(dataset_id, stamp) if cache and flat else None
        if arrays is None and flat:
            arrays = _read_hdf5(data_path / MAIN_FILE, int(meta["total_episodes"]))
            if cache:
                _flat_save(dataset_id, stamp, arrays)  # type: ignore[arg-type]
        elif arrays is None:
            arrays = _read_iterated(dataset_id)
    except (OSError, KeyError) as e:
        raise StoreError(f"{data_path}: cannot read dataset {dataset_id!r} ({e}); the file may be "
                         "truncated: delete the folder and import or generate it again") from e
    ours = dict(meta.get("condt", {}))
    registry_name = name or ours.get("name") or dataset_id
    spec = DATASETS.get(registry_name)
    metadata: dict[str, Any] = {
        **{k: v for k, v in ours.items() if k not in ("summary", "name", "source", "env_id")},
        "minari_id": dataset_id,
        "minari_version": meta.get("minari_version"),
    }
    for key in ("ref_min_score", "ref_max_score"):
        if meta.get(key) is not None:
            metadata[key] = float(meta[key])
        elif spec is not None:
            metadata[key] = getattr(spec, key)
    if ours:
        metadata.setdefault("ref_scores_from", "d4rl-infos")
    elif "ref_min_score" in meta:
        metadata["ref_scores_from"] = "minari-metadata"
    if any(s is not None for s in arrays["seeds"]):
        metadata["episode_seeds"] = [(-1 if s is None else int(s)) for s in arrays["seeds"]]
    lengths = arrays["episode_lengths"]
    ds = OfflineDataset(
        name=registry_name,
        env_id=ours.get("env_id") or _env_id(meta) or (spec.env_id if spec else ""),
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        episode_starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]),
        episode_lengths=lengths,
        source=ours.get("source") or f"minari:{dataset_id}",
        terminals=arrays["terminals"],
        metadata=metadata,
        frame_stack=int(ours.get("frame_stack", 1)),
        final_observations=arrays["final_observations"],
    )
    if cache:
        _CACHE[dataset_id] = (stamp, ds)  # type: ignore[assignment]
        return _view(ds, name)
    return ds


def _is_image_space(meta: dict[str, Any]) -> bool:
    raw = meta.get("observation_space")
    if not isinstance(raw, str):
        return False
    with contextlib.suppress(Exception):
        from minari.dataset.minari_storage import is_image_space
        from minari.serialization import deserialize_space

        return is_image_space(deserialize_space(raw))
    return False


def _view(ds: OfflineDataset, name: str | None) -> OfflineDataset:
    """A shallow copy of a cached dataset: arrays shared (treat them as read-only), metadata own."""
    import copy

    out = copy.copy(ds)
    out.metadata = copy.deepcopy(ds.metadata)
    if name is not None:
        out.name = name
    return out


def episode_lengths(dataset_id: str) -> np.ndarray:
    """Steps per episode, from the HDF5 shapes alone (nothing is read but the file's index)."""
    meta = read_metadata(dataset_id)
    if meta.get("data_format") != "hdf5":
        return np.asarray(load_minari(dataset_id).episode_lengths)
    path = dataset_path(dataset_id) / "data" / MAIN_FILE
    try:
        with h5py.File(path, "r") as f:
            return np.array([f[f"episode_{i}"]["rewards"].shape[0]
                             for i in range(int(meta["total_episodes"]))], dtype=np.int64)
    except (OSError, KeyError) as e:
        raise StoreError(f"{path}: cannot read the episodes of {dataset_id!r} ({e})") from e


def episode_rewards(dataset_id: str) -> list[np.ndarray]:
    """Per-episode reward arrays only (cheap: for listings without loading observations)."""
    meta = read_metadata(dataset_id)
    if meta.get("data_format") != "hdf5":
        ds = load_minari(dataset_id)
        return np.split(ds.rewards, ds.episode_starts[1:])
    path = dataset_path(dataset_id) / "data" / MAIN_FILE
    try:
        with h5py.File(path, "r") as f:
            return [f[f"episode_{i}"]["rewards"][()] for i in range(int(meta["total_episodes"]))]
    except (OSError, KeyError) as e:
        raise StoreError(f"{path}: cannot read rewards of {dataset_id!r} ({e})") from e
