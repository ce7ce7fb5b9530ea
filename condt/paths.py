"""Where ConDT Lab keeps its data: one data home, ``$CONDT_HOME`` (default ``~/.condt``)."""

from __future__ import annotations

from pathlib import Path

from condt.settings import get_settings, set_environment


def condt_home() -> Path:
    home = (get_settings().home or Path.home() / ".condt").expanduser()
    home.mkdir(parents=True, exist_ok=True)
    return home


def datasets_dir() -> Path:
    """The Minari store (``MINARI_DATASETS_PATH`` is pointed here before minari is used)."""
    d = condt_home() / "datasets"
    d.mkdir(parents=True, exist_ok=True)
    set_environment({"MINARI_DATASETS_PATH": str(d)})
    return d


def runs_dir() -> Path:
    d = condt_home() / "runs"
    d.mkdir(parents=True, exist_ok=True)
    return d
