"""Registry names: unknown names, missing datasets (the three ways), listings and info."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from data_helpers import run_cli

from condt.data import registry
from condt.data.catalog import DATASETS
from condt.data.registry import DatasetNotAvailable, load_dataset


@pytest.mark.parametrize("name", ["hopper-medium-replay", "breakout", "pen"])
def test_missing_dataset_message_names_the_three_ways(home: Path, name: str):
    with pytest.raises(DatasetNotAvailable) as err:
        load_dataset(name)
    msg = str(err.value)
    assert isinstance(err.value, FileNotFoundError)
    assert f"condt data generate {name}" in msg
    assert ("condt data import dqn-replay" if name == "breakout" else "condt data import d4rl FILE") in msg
    assert "$CONDT_HOME/datasets/<id>" in msg and str(home / "datasets") in msg


def test_unknown_name_lists_the_known_ones(home: Path, capsys):
    with pytest.raises(KeyError) as err:
        load_dataset("hopper-expert")
    assert "unknown dataset 'hopper-expert'" in str(err.value)
    assert all(n in str(err.value) for n in DATASETS)
    assert run_cli("data", "info", "hopper-expert") == 2
    assert run_cli("data", "generate", "hopper-expert", "--quiet") == 2
    assert "known datasets" in capsys.readouterr().err


def test_list_shows_all_sixteen_and_info_explains_a_missing_one(home: Path, capsys, hopper_small):
    import copy

    from condt.data import store

    hopper_small = copy.copy(hopper_small)  # the fixture is shared: do not mutate it
    hopper_small.metadata = {"ref_min_score": -20.272305, "ref_max_score": 3234.3}
    store.save_dataset(hopper_small, store.dataset_id_for("hopper-medium", "imported"))
    rows = registry.available_datasets()
    assert [r["name"] for r in rows] == list(DATASETS)
    hop = rows[0]
    assert hop["available"] and hop["source"] == hopper_small.source
    assert hop["episodes"] == hopper_small.num_episodes
    assert hop["return_max"] == pytest.approx(hopper_small.episode_returns.max())
    assert sum(r["available"] for r in rows) == 1
    assert run_cli("data", "list", "--json") == 0
    assert len(json.loads(capsys.readouterr().out)) == 16
    assert run_cli("data", "list") == 0
    assert "hopper-medium" in capsys.readouterr().out
    assert run_cli("data", "info", "hopper-medium") == 0
    assert "condt/imported/hopper/medium-v0" in capsys.readouterr().out
    assert run_cli("data", "info", "qbert") == 1
    assert "condt data import dqn-replay DIR --game qbert" in capsys.readouterr().out


def test_imported_data_wins_over_generated(home: Path, hopper_small):
    from condt.data import store

    generated = store.dataset_id_for("hopper-medium", "generated")
    store.save_dataset(hopper_small, generated)
    assert registry.resolve("hopper-medium").kind == "generated"
    store.save_dataset(hopper_small, store.dataset_id_for("hopper-medium", "imported"))
    res = registry.resolve("hopper-medium")
    assert res.kind == "imported"
    ds = load_dataset("hopper-medium")
    assert ds.metadata["resolved_from"] == "imported" and ds.metadata["dataset_source"] == ds.source
