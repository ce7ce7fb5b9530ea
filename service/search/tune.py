"""Ray Tune, imported once (in the background when the service starts), and its searchers' and
schedulers' checkpoints as bytes, for the sweep's row."""

from __future__ import annotations

import importlib
import logging
import tempfile
import threading
from pathlib import Path

log = logging.getLogger("service.search")
TUNE_MODULES = ("ray.tune", "ray.tune.schedulers", "ray.tune.search", "ray.tune.search.optuna", "optuna")
_import_lock = threading.Lock()
_imported = False


def import_tune() -> None:
    """Import Ray Tune's modules once, in one thread at a time: two threads importing its
    packages at once meet a partly initialised module (its imports are circular)."""
    global _imported
    if _imported:
        return
    with _import_lock:
        if not _imported:
            for name in TUNE_MODULES:
                importlib.import_module(name)
            _imported = True


def warm_up() -> threading.Thread:
    """`import_tune` in a daemon thread (a request that needs Tune meanwhile waits for it)."""
    def load() -> None:
        try:
            import_tune()
        except Exception:  # noqa: BLE001 - the first search says what is missing, if anything
            log.warning("Ray Tune could not be imported", exc_info=True)

    thread = threading.Thread(target=load, name="condt-tune-import", daemon=True)
    thread.start()
    return thread


def saved(obj) -> bytes:
    """`obj.save(path)` (Tune's checkpoint of a searcher or scheduler) as bytes."""
    with tempfile.TemporaryDirectory(prefix="condt-tune-") as d:
        path = Path(d) / "state.pkl"
        obj.save(str(path))
        return path.read_bytes()


def restored(obj, data: bytes):
    """`obj` after Tune's `restore` of bytes that `saved` made."""
    with tempfile.TemporaryDirectory(prefix="condt-tune-") as d:
        path = Path(d) / "state.pkl"
        path.write_bytes(data)
        obj.restore(str(path))
    return obj
