"""Every data test gets its own CONDT_HOME (never ~/.condt) and a fresh in-process load cache."""

from __future__ import annotations

from pathlib import Path

import pytest

from condt.data import store


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("CONDT_HOME", str(tmp_path / "condt-home"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    yield tmp_path / "condt-home"
    store.invalidate_cache()
