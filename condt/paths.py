"""Where ConDT Lab keeps its data: one data home, ``$CONDT_HOME`` (default ``~/.condt``)."""

from __future__ import annotations

import os
from pathlib import Path


def condt_home() -> Path:
    home = Path(os.environ.get("CONDT_HOME") or Path.home() / ".condt").expanduser()
    home.mkdir(parents=True, exist_ok=True)
    return home


def datasets_dir() -> Path:
    """The Minari store (``MINARI_DATASETS_PATH`` is pointed here before minari is used)."""
    d = condt_home() / "datasets"
    d.mkdir(parents=True, exist_ok=True)
    os.environ["MINARI_DATASETS_PATH"] = str(d)
    return d


def runs_dir() -> Path:
    d = condt_home() / "runs"
    d.mkdir(parents=True, exist_ok=True)
    return d
