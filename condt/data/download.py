"""``condt data download NAME``: fetch the official Minari datasets a registry name resolves to.

What is fetched is exactly what `condt.data.registry.resolve` reads in its second step:

* gym ``medium``: ``mujoco/<env>/medium-v0``;
* gym ``medium-expert``: ``mujoco/<env>/medium-v0`` and ``mujoco/<env>/expert-v0`` (concatenated on load);
* Adroit: ``D4RL/<task>/cloned-v2`` and ``D4RL/<task>/expert-v2`` (mixed 75/25 on load);
* gym ``medium-replay`` and Atari: nothing (Minari has no medium-replay; its Atari sets are PPO
  experts, not DQN-replay), refused with the ways to get them.

Downloads go through ``minari.download_dataset`` (Minari's remote: ``$MINARI_REMOTE``, default
``hf://farama-minari``; Hugging Face's endpoint honours ``HF_ENDPOINT``). Each one is fetched into a
private staging root (``datasets/.staging/download-<uuid>``, which Minari never lists), checked, and
renamed into place, so a failed or interrupted download leaves nothing in the store.

Without network Minari's client retries for about 25 s (longer if DNS hangs), so the remote is probed
first: one HTTP request, no retries, run in a daemon thread that is given `timeout` seconds in all
(name resolution included). No answer → `DownloadError` naming the other two ways to get the data.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import threading
import urllib.error
import urllib.parse
import urllib.request
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path

from condt.data import store
from condt.data.catalog import get_spec
from condt.paths import datasets_dir
from condt.settings import get_settings, scoped_environment

PROBE_TIMEOUT = 10.0  # seconds for the remote to answer one request, name resolution included
DEFAULT_REMOTE = "hf://farama-minari"  # Minari's own default (minari.storage.remotes)
GYM_VERSION = "v0"  # mujoco/<env>/{medium,expert}-v0: Minari's MuJoCo-v5 datasets
ADROIT_VERSION = "v2"  # D4RL/<task>/{cloned,expert}-v2


class DownloadError(RuntimeError):
    """A download could not be made (no network, remote error); nothing was left in the store."""


class NotDownloadable(ValueError):
    """The name has no official Minari counterpart; the message says how to get it instead."""


# -- which ids ---------------------------------------------------------------------------------
def official_ids(name: str) -> tuple[str, ...]:
    """The official Minari ids `name` resolves to (see the module docstring).

    Raises `UnknownDatasetName` for a name outside the 16 and `NotDownloadable` for the gym
    medium-replay sets and Atari.
    """
    spec = get_spec(name)
    if spec.domain == "gym":
        if spec.quality == "medium":
            return (f"mujoco/{spec.env_name}/medium-{GYM_VERSION}",)
        if spec.quality == "medium-expert":
            return (f"mujoco/{spec.env_name}/medium-{GYM_VERSION}",
                    f"mujoco/{spec.env_name}/expert-{GYM_VERSION}")
        raise NotDownloadable(
            f"'{name}' cannot be downloaded: Minari publishes no {spec.quality} dataset (its "
            f"mujoco/{spec.env_name} sets are simple, medium and expert). Get it one of two ways:\n"
            + _other_ways(name))
    if spec.domain == "adroit":
        return (f"D4RL/{name}/cloned-{ADROIT_VERSION}", f"D4RL/{name}/expert-{ADROIT_VERSION}")
    raise NotDownloadable(
        f"'{name}' cannot be downloaded: Minari's atari/{name}/expert-v0 is a PPO expert, not the "
        f"DQN-replay data the paper uses. Get it one of two ways:\n" + _other_ways(name))


def _other_ways(name: str) -> str:
    from condt.data.registry import import_command

    return (f"  1. generate it here:  condt data generate {name} [--transitions N] [--seed S]\n"
            f"  2. import real data:  {import_command(name)}")


# -- the remote --------------------------------------------------------------------------------
def remote() -> str:
    """Minari's remote as ``download_dataset`` will use it: ``$MINARI_REMOTE`` or its default."""
    try:
        from minari.storage.remotes import DEFAULT_REMOTE as minari_default
    except ImportError:  # a Minari without the constant: the same default
        minari_default = DEFAULT_REMOTE
    return get_settings().minari_remote or minari_default


def probe_url(remote_path: str | None = None) -> str:
    """One cheap URL of the remote that answers when it is reachable."""
    remote_path = remote_path or remote()
    kind, sep, bucket = remote_path.partition("://")
    if kind == "hf" and sep:
        from huggingface_hub import constants

        query = urllib.parse.urlencode({"author": bucket.split("/")[0], "limit": 1})
        return f"{constants.ENDPOINT.rstrip('/')}/api/datasets?{query}"
    if kind == "gcp" and sep:
        return f"https://storage.googleapis.com/storage/v1/b/{urllib.parse.quote(bucket)}/o?maxResults=1"
    raise DownloadError(f"unsupported Minari remote {remote_path!r} (MINARI_REMOTE): expected "
                        "hf://<organisation> or gcp://<bucket>")


def check_remote(timeout: float = PROBE_TIMEOUT, remote_path: str | None = None) -> None:
    """Raise `DownloadError` unless the remote answers one request within `timeout` seconds.

    The request runs in a daemon thread the caller waits for at most `timeout` seconds, so a
    hanging name lookup (which socket timeouts do not cover) cannot hold the caller longer.
    """
    url = probe_url(remote_path)
    outcome: dict[str, object] = {}

    def probe() -> None:
        request = urllib.request.Request(url, headers={"User-Agent": "condt-data-download"})
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                outcome["status"] = response.status
        except urllib.error.HTTPError as e:  # an answer: the remote is reachable
            outcome["status"] = e.code
        except Exception as e:  # noqa: BLE001  (any failure is reported as unreachable)
            outcome["error"] = e

    thread = threading.Thread(target=probe, name="condt-minari-probe", daemon=True)
    thread.start()
    thread.join(timeout)
    where = f"{remote_path or remote()} ({url.split('?')[0]})"
    err = outcome.get("error")
    reason = getattr(err, "reason", err)
    if thread.is_alive() or isinstance(reason, TimeoutError):  # socket.timeout is TimeoutError
        raise DownloadError(f"the Minari remote {where} did not answer within {timeout:g} s")
    if err is not None:
        raise DownloadError(f"cannot reach the Minari remote {where}: {reason}")
    status = int(outcome["status"])  # type: ignore[call-overload]
    if status >= 500:
        raise DownloadError(f"the Minari remote {where} answered HTTP {status}")


def _hf_offline() -> bool:
    """Whether huggingface_hub refuses network access (``HF_HUB_OFFLINE``, read when it is imported)."""
    if get_settings().hf_hub_offline:
        return True
    with contextlib.suppress(Exception):
        from huggingface_hub import constants

        return bool(getattr(constants, "HF_HUB_OFFLINE", False))
    return False


@contextlib.contextmanager
def _hf_online() -> Iterator[None]:
    """huggingface_hub's offline switch off for the duration (it reads ``constants.HF_HUB_OFFLINE``
    on every request), then back as it was."""
    from huggingface_hub import constants

    saved = getattr(constants, "HF_HUB_OFFLINE", False)
    constants.HF_HUB_OFFLINE = False
    try:
        with scoped_environment(HF_HUB_OFFLINE="0"):
            yield
    finally:
        constants.HF_HUB_OFFLINE = saved


# -- downloading -------------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet(progress: bool) -> Iterator[None]:
    """No Minari prints (they name the staging folder); without `progress` no Hugging Face
    progress bars either."""
    from huggingface_hub.utils import are_progress_bars_disabled, disable_progress_bars, enable_progress_bars

    was_disabled = are_progress_bars_disabled()
    if not progress:
        disable_progress_bars()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        if not progress and not was_disabled:
            enable_progress_bars()


def _check_complete(staged: Path, dataset_id: str) -> None:
    """The staged dataset has its metadata and data files (the Hugging Face client can return an
    existing folder without downloading anything when the remote fails mid-way)."""
    data = staged / "data"
    try:
        meta = json.loads((data / store.METADATA_FILE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DownloadError(f"the download of {dataset_id} is incomplete (no readable "
                            f"data/{store.METADATA_FILE}: {e})") from None
    files = [p for p in data.rglob("*") if p.is_file() and p.name != store.METADATA_FILE]
    if not files or (meta.get("data_format") == "hdf5" and not (data / store.MAIN_FILE).is_file()):
        raise DownloadError(f"the download of {dataset_id} is incomplete (no data files)")


def _place(staging: Path, root: Path, dataset_id: str) -> None:
    """Move a staged dataset (and its namespaces' metadata) into the store in one rename."""
    parts = dataset_id.split("/")[:-1]
    for i in range(1, len(parts) + 1):
        ns = Path(*parts[:i]) / "namespace_metadata.json"
        if (staging / ns).is_file() and not (root / ns).is_file():
            (root / ns).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(staging / ns, root / ns)
    store._ensure_namespaces(root, dataset_id)  # levels the remote had no metadata for
    store.swap_into_place(root, staging / dataset_id, root / dataset_id)
    store.invalidate_cache(dataset_id)


def _fetch(dataset_id: str, root: Path, progress: bool) -> None:
    import minari

    staging = root / ".staging" / f"download-{uuid.uuid4().hex}"
    staging.mkdir(parents=True)
    try:
        with store._minari_root(staging), _quiet(progress), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "a newer version exists" and the like
            try:
                minari.download_dataset(dataset_id)  # into the empty staging root: always fetched
            except Exception as e:  # noqa: BLE001  (Minari, Hugging Face and network errors alike)
                raise DownloadError(f"downloading {dataset_id} failed: {type(e).__name__}: "
                                    f"{str(e).strip() or repr(e)}") from e
        _check_complete(staging / dataset_id, dataset_id)
        _place(staging, root, dataset_id)
        if progress:
            print(f"  -> {root / dataset_id}", flush=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def download(name: str, progress: bool = True, force: bool = False,
             timeout: float = PROBE_TIMEOUT, lift_hf_offline: bool = False) -> list[str]:
    """Download the official Minari dataset(s) for registry dataset `name` into the store.

    Returns the ids, in the order `resolve` combines them; ids already in the store are kept
    unless `force`. Raises `UnknownDatasetName` (not one of the 16), `NotDownloadable` (no official
    counterpart) or `DownloadError` (remote unreachable within `timeout` s, a failed download, or
    ``HF_HUB_OFFLINE`` set without `lift_hf_offline`); a dataset is stored whole or not at all.

    `lift_hf_offline` turns Hugging Face's offline mode off for this download only: the `condt` CLI
    runs with ``HF_HUB_OFFLINE=1`` by default, and `condt data download` asks for the network.
    """
    ids = official_ids(name)
    root = datasets_dir()
    present = {i for i in ids if store.exists(i)}
    missing = [i for i in ids if force or i not in present]
    fetched: list[str] = []
    if progress:
        for dataset_id in ids:
            if dataset_id not in missing:
                print(f"{dataset_id}: already in the store (--force downloads it again)", flush=True)
    if not missing:
        return list(ids)
    try:
        check_remote(timeout)
        hf = remote().startswith("hf://")
        if hf and _hf_offline() and not lift_hf_offline:
            raise DownloadError("HF_HUB_OFFLINE is set, so the Hugging Face client refuses network "
                                "access; unset it to download")
        with _hf_online() if hf and lift_hf_offline else contextlib.nullcontext():
            for i, dataset_id in enumerate(missing, 1):
                if progress:
                    print(f"[{i}/{len(missing)}] {dataset_id}", flush=True)
                _fetch(dataset_id, root, progress)
                fetched.append(dataset_id)
    except DownloadError as e:
        notes = [f"{', '.join(fetched)} arrived whole and is stored"] if fetched else []
        unchanged = [i for i in missing if i in present and i not in fetched]
        if unchanged:
            notes.append(f"the stored {', '.join(unchanged)} is unchanged")
        kept = f" ({'; '.join(notes)})" if notes else ""
        raise DownloadError(f"{e}; '{name}' was not downloaded{kept}. Get it one of two other "
                            f"ways:\n{_other_ways(name)}") from e
    return list(ids)
