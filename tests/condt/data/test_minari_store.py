"""The Minari store: official local ids resolve and load exactly; our writes are atomic."""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from data_helpers import staging_empty, stored_ids
from minari.data_collector import EpisodeBuffer

from condt.data import registry, store
from condt.data.registry import load_dataset
from condt.data.trajectories import OfflineDataset


def make_minari(dataset_id: str, lengths: list[int], obs_dim: int, act_dim: int, env_id: str,
                seed: int = 0, reward_offset: float = 0.0) -> list[dict[str, np.ndarray]]:
    """A tiny Minari dataset built the jax-free way an outside tool would (not via our store)."""
    os.environ["MINARI_DATASETS_PATH"] = str(store.datasets_dir())
    rng = np.random.default_rng(seed)
    episodes, buffers = [], []
    for i, t in enumerate(lengths):
        ep = {"observations": rng.normal(size=(t + 1, obs_dim)),
              "actions": rng.uniform(-1, 1, size=(t, act_dim)).astype(np.float32),
              "rewards": rng.uniform(0, 1, size=t) + reward_offset,
              "terminations": np.eye(1, t, t - 1, dtype=bool)[0] if i % 2 == 0 else np.zeros(t, bool),
              "truncations": np.zeros(t, bool) if i % 2 == 0 else np.eye(1, t, t - 1, dtype=bool)[0]}
        episodes.append(ep)
        buffers.append(EpisodeBuffer(id=i, seed=i, **ep))
    obs_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    act_space = gym.spaces.Box(-1, 1, (act_dim,), np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari warns about optional fields left empty
        minari.create_dataset_from_buffers(dataset_id, buffers, observation_space=obs_space,
                                           action_space=act_space, algorithm_name="test",
                                           author="test", code_permalink="test", description="test")
    return episodes


def check_same(ds: OfflineDataset, episodes: list[dict[str, np.ndarray]]) -> None:
    lengths = [len(e["rewards"]) for e in episodes]
    np.testing.assert_array_equal(ds.episode_lengths, lengths)
    np.testing.assert_array_equal(ds.episode_starts, np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    np.testing.assert_allclose(ds.observations, np.concatenate([e["observations"][:-1] for e in episodes]),
                               rtol=1e-6)
    np.testing.assert_allclose(ds.final_observations, np.stack([e["observations"][-1] for e in episodes]),
                               rtol=1e-6)
    np.testing.assert_array_equal(ds.actions, np.concatenate([e["actions"] for e in episodes]))
    rewards = np.concatenate([e["rewards"] for e in episodes])
    np.testing.assert_allclose(ds.rewards, rewards, rtol=1e-6)
    np.testing.assert_array_equal(ds.terminals, np.concatenate([e["terminations"] for e in episodes]))
    rtg = np.concatenate([e["rewards"][::-1].cumsum()[::-1] for e in episodes])
    np.testing.assert_allclose(ds.returns_to_go, rtg, rtol=1e-5)


def test_official_minari_medium_resolves_and_loads_exactly(home: Path):
    eps = make_minari("mujoco/hopper/medium-v0", [5, 8, 3], 11, 3, "Hopper-v5")
    ds = load_dataset("hopper-medium")
    assert ds.source == "minari:mujoco/hopper/medium-v0"
    assert ds.metadata["ref_max_score"] == pytest.approx(3234.3)  # D4RL table when Minari has none
    check_same(ds, eps)
    # what the presets need, read without loading the observations, is what loading gives
    assert registry.dataset_facts("hopper-medium") == registry.DatasetFacts.of(ds)


def test_medium_expert_concatenates_minari_medium_and_expert(home: Path):
    med = make_minari("mujoco/walker2d/medium-v0", [4, 6], 17, 6, "Walker2d-v5", seed=1)
    exp = make_minari("mujoco/walker2d/expert-v0", [7], 17, 6, "Walker2d-v5", seed=2, reward_offset=5)
    ds = load_dataset("walker2d-medium-expert")
    assert ds.source == "minari:mujoco/walker2d/medium-v0+mujoco/walker2d/expert-v0"
    check_same(ds, med + exp)
    assert registry.dataset_facts("walker2d-medium-expert") == registry.DatasetFacts.of(ds)
    with pytest.raises(registry.DatasetNotAvailable):  # Minari has no medium-replay
        load_dataset("walker2d-medium-replay")


def test_real_adroit_mix_takes_75_25_from_cloned_and_expert(home: Path, monkeypatch):
    monkeypatch.setattr(registry, "ADROIT_MIX", (("cloned", 3), ("expert", 1)))  # 3750/1250 scaled
    cloned = make_minari("D4RL/pen/cloned-v2", [3, 4, 5, 6, 7], 45, 24, "AdroitHandPen-v1", seed=3)
    expert = make_minari("D4RL/pen/expert-v2", [9, 9], 45, 24, "AdroitHandPen-v1", seed=4,
                         reward_offset=10)
    ds = load_dataset("pen")
    assert ds.source == "minari:D4RL/pen/cloned-v2+D4RL/pen/expert-v2"
    assert ds.metadata["mix_episodes"] == {"cloned": 3, "expert": 1}
    keep = registry.mix_selection({"cloned": 5, "expert": 2})
    check_same(ds, [cloned[i] for i in keep["cloned"]] + [expert[i] for i in keep["expert"]])
    row = registry.describe("pen")
    assert row["episodes"] == 4 and row["transitions"] == ds.num_transitions
    assert row["return_mean"] == pytest.approx(ds.episode_returns.mean())
    facts = registry.dataset_facts("pen")
    assert facts == registry.DatasetFacts.of(ds) and facts.max_episode_length == 9


def test_save_then_plain_minari_load_round_trips(home: Path, hopper_small: OfflineDataset):
    dataset_id = store.save_dataset(hopper_small, "condt/test/hopper/roundtrip-v0")
    md = minari.load_dataset(dataset_id)
    assert md.total_steps == hopper_small.num_transitions
    assert md.total_episodes == hopper_small.num_episodes
    back = store.load_minari(dataset_id)
    np.testing.assert_array_equal(back.observations, hopper_small.observations)
    np.testing.assert_array_equal(back.actions, hopper_small.actions)
    np.testing.assert_array_equal(back.episode_lengths, hopper_small.episode_lengths)
    np.testing.assert_allclose(back.returns_to_go, hopper_small.returns_to_go)
    assert back.source == hopper_small.source


def test_a_new_process_maps_the_flat_arrays_and_a_rewritten_dataset_is_read_again(
        home: Path, hopper_small: OfflineDataset):
    """The first load writes the arrays as .npy files under $CONDT_HOME/cache; a later one (here:
    after the in-process cache is dropped, as in a fresh trial process) maps them, equal to the
    HDF5 read. A write into the mapped arrays stays in the process; a dataset saved again is read
    from its new files."""
    dataset_id = store.save_dataset(hopper_small, "condt/test/hopper/flat-v0")
    first = store.load_minari(dataset_id)
    assert not isinstance(first.observations, np.memmap)
    assert (store.flat_cache_dir(dataset_id) / "observations.npy").is_file()
    store.invalidate_cache()
    mapped = store.load_minari(dataset_id)
    assert isinstance(mapped.observations, np.memmap)
    for key in ("observations", "actions", "rewards", "terminals", "episode_lengths", "final_observations"):
        a, b = getattr(first, key), getattr(mapped, key)
        assert a.dtype == b.dtype and np.array_equal(a, b), key
    assert mapped.metadata == first.metadata
    mapped.observations[0] += 1.0  # copy-on-write: not in the file
    store.invalidate_cache()
    np.testing.assert_array_equal(store.load_minari(dataset_id).observations, first.observations)

    halved = dataclasses.replace(hopper_small, rewards=hopper_small.rewards * 0.5)
    store.save_dataset(halved, dataset_id)
    store.invalidate_cache()
    np.testing.assert_allclose(store.load_minari(dataset_id).rewards, hopper_small.rewards * 0.5)


def test_a_failed_write_leaves_nothing_and_keeps_the_old_dataset(home: Path,
                                                                 hopper_small: OfflineDataset,
                                                                 monkeypatch):
    dataset_id = store.save_dataset(hopper_small, "condt/test/hopper/atomic-v0")
    before = store.load_minari(dataset_id, cache=False).observations.copy()
    real = store._episode_buffers

    def failing(ds):
        for i, buf in enumerate(real(ds)):
            if i == 2:
                raise RuntimeError("disk full (simulated)")
            yield buf

    monkeypatch.setattr(store, "_episode_buffers", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        store.save_dataset(hopper_small, dataset_id)
    with pytest.raises(RuntimeError):
        store.save_dataset(hopper_small, "condt/test/hopper/never-v0")
    assert stored_ids(home) == ["condt/test/hopper/atomic-v0"] and staging_empty(home)
    np.testing.assert_array_equal(store.load_minari(dataset_id, cache=False).observations, before)
