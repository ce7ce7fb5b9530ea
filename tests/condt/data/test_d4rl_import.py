"""D4RL HDF5: a tiny file in the real layout imports and loads back exactly; bad files do not."""

from __future__ import annotations

from pathlib import Path

import h5py
import minari
import numpy as np
import pytest
from data_helpers import run_cli, staging_empty, stored_ids

from condt.data.registry import load_dataset


def write_d4rl(path: Path, n: int = 25, obs_dim: int = 11, act_dim: int = 3, timeouts: bool = True,
               **override: np.ndarray) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    arrays = {
        "observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.uniform(0, 3, size=n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "next_observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
    }
    arrays["terminals"][[6, 15]] = True  # episodes [0..6], [7..15]
    if timeouts:
        arrays["timeouts"] = np.zeros(n, dtype=bool)
        arrays["timeouts"][20] = True  # [16..20], then a partial [21..24]
    arrays.update(override)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return arrays


def hand_rtg(rewards: np.ndarray, bounds: list[tuple[int, int]]) -> np.ndarray:
    out = np.zeros(len(rewards))
    for s, e in bounds:
        for t in range(s, e):
            out[t] = sum(float(r) for r in rewards[t:e])
    return out


def test_d4rl_import_then_load_gives_same_arrays_boundaries_and_rtg(home: Path, tmp_path: Path):
    src = write_d4rl(tmp_path / "hopper-medium-replay-v2.hdf5")
    assert run_cli("data", "import", "d4rl", str(tmp_path / "hopper-medium-replay-v2.hdf5"),
                   "--name", "hopper-medium-replay") == 0
    ds = load_dataset("hopper-medium-replay")
    bounds = [(0, 7), (7, 16), (16, 21), (21, 25)]
    assert ds.source == "d4rl:hopper-medium-replay-v2.hdf5"
    assert ds.env_id == "Hopper-v5"
    np.testing.assert_array_equal(ds.episode_starts, [s for s, _ in bounds])
    np.testing.assert_array_equal(ds.episode_lengths, [e - s for s, e in bounds])
    np.testing.assert_array_equal(ds.observations, src["observations"])
    np.testing.assert_array_equal(ds.actions, src["actions"])
    np.testing.assert_array_equal(ds.rewards, src["rewards"])
    np.testing.assert_array_equal(ds.terminals, src["terminals"])
    np.testing.assert_allclose(ds.returns_to_go, hand_rtg(src["rewards"], bounds), rtol=1e-6)
    np.testing.assert_array_equal(ds.timesteps[:8], [0, 1, 2, 3, 4, 5, 6, 0])
    # the (T+1)-th Minari observation is D4RL's next_observation of the episode's last step
    np.testing.assert_array_equal(ds.final_observations, src["next_observations"][[6, 15, 20, 24]])
    assert ds.metadata["ref_min_score"] == pytest.approx(-20.272305)
    assert ds.metadata["ref_max_score"] == pytest.approx(3234.3)
    # ... and the stored dataset is a plain Minari dataset
    md = minari.load_dataset("condt/imported/hopper/medium-replay-v0")
    assert md.total_episodes == 4 and md.total_steps == 25
    ep = next(md.iterate_episodes())
    np.testing.assert_array_equal(ep.observations[:-1], src["observations"][:7])
    assert bool(ep.terminations[-1]) and not bool(md[3].truncations[:-1].any())
    assert md.recover_environment().spec.id == "Hopper-v5"


def test_d4rl_file_without_timeouts_splits_every_max_ep_len_steps(home: Path, tmp_path: Path):
    n = 2500
    write_d4rl(tmp_path / "old.hdf5", n=n, timeouts=False, terminals=np.zeros(n, dtype=bool))
    assert run_cli("data", "import", "d4rl", str(tmp_path / "old.hdf5"), "--name", "hopper-medium") == 0
    ds = load_dataset("hopper-medium")
    np.testing.assert_array_equal(ds.episode_lengths, [1000, 1000, 500])


@pytest.mark.parametrize("problem, expect", [
    ("truncated", "truncated or corrupt"),
    ("nan", "NaN"),
    ("obs_shape", "expected (N, 11)"),
    ("length", "rows but 'observations' has"),
    ("missing", "missing D4RL keys"),
    ("not_hdf5", "not a readable HDF5 file"),
])
def test_bad_d4rl_files_give_clear_errors_and_leave_nothing(home: Path, tmp_path: Path, capsys,
                                                            problem: str, expect: str):
    path = tmp_path / f"{problem}.hdf5"
    if problem == "truncated":
        write_d4rl(path, n=20_000)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif problem == "nan":
        obs = np.ones((25, 11), dtype=np.float32)
        obs[3, 4] = np.nan
        write_d4rl(path, observations=obs)
    elif problem == "obs_shape":
        write_d4rl(path, obs_dim=17)
    elif problem == "length":
        write_d4rl(path, rewards=np.ones(24, dtype=np.float32))
    elif problem == "missing":
        with h5py.File(path, "w") as f:
            f.create_dataset("observations", data=np.zeros((5, 11)))
    else:
        path.write_bytes(b"this is not hdf5" * 100)
    assert run_cli("data", "import", "d4rl", str(path), "--name", "hopper-medium") == 2
    err = capsys.readouterr().err
    assert str(path) in err and expect in err
    assert stored_ids(home) == [] and staging_empty(home)


def test_d4rl_import_with_an_unknown_name_lists_the_known_ones(home: Path, tmp_path: Path, capsys):
    write_d4rl(tmp_path / "x.hdf5")
    assert run_cli("data", "import", "d4rl", str(tmp_path / "x.hdf5"), "--name", "hopper-best") == 2
    err = capsys.readouterr().err
    assert "unknown dataset name 'hopper-best'" in err and "walker2d-medium-expert" in err


def test_imported_adroit_halves_make_the_75_25_mix(home: Path, tmp_path: Path, monkeypatch):
    from condt.data import registry

    monkeypatch.setattr(registry, "ADROIT_MIX", (("cloned", 3), ("expert", 1)))
    n = 100  # pen: 45-dim observations, 24-dim actions, episodes of 100 steps (no timeouts key)
    for part, count in (("cloned", 5), ("expert", 2)):
        write_d4rl(tmp_path / f"pen-{part}-v1.hdf5", n=n * count, obs_dim=45, act_dim=24,
                   timeouts=False, terminals=np.zeros(n * count, dtype=bool))
        assert run_cli("data", "import", "d4rl", str(tmp_path / f"pen-{part}-v1.hdf5"),
                       "--name", f"pen-{part}") == 0
    ds = load_dataset("pen")
    assert ds.source == "d4rl:pen-cloned-v1.hdf5+d4rl:pen-expert-v1.hdf5"
    assert ds.metadata["mix_episodes"] == {"cloned": 3, "expert": 1}
    assert ds.num_episodes == 4 and (ds.episode_lengths == 100).all()
    assert registry.describe("pen")["source"] == ds.source
