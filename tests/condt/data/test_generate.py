"""Generators: real (small) datasets made here, stored, loadable with plain `minari.load_dataset`."""

from __future__ import annotations

import time
from pathlib import Path

import minari
import numpy as np
import pytest
from data_helpers import run_cli

from condt.data import store
from condt.data.generators import generate
from condt.data.registry import load_dataset

# The demo/test budget: ARS for 300k env steps (~30 s on 2 free cores) reaches a hopper expert
# of ~900 and a medium snapshot of ~1/3 of that.
HOPPER_BUDGET = {"ars_steps": 300_000, "progress": False}


@pytest.fixture(scope="module")
def gen_home(tmp_path_factory) -> Path:
    """One data home for the module, so the trained ARS policies are cached across tests."""
    home = tmp_path_factory.mktemp("gen-home")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CONDT_HOME", str(home))
        mp.delenv("MINARI_DATASETS_PATH", raising=False)
        store.invalidate_cache()
        yield home
    store.invalidate_cache()


@pytest.fixture(scope="module")
def hopper_medium(gen_home: Path):
    return generate("hopper-medium", transitions=20_000, seed=0, **HOPPER_BUDGET)


@pytest.mark.slow(reason="trains an ARS learner for 300k steps first (45 s): the fallback path")
def test_generated_hopper_medium_is_a_third_of_the_expert_and_loads_with_minari(gen_home, hopper_medium):
    ds = hopper_medium
    expert = ds.metadata["policy_returns"]["expert"]
    ratio = ds.episode_returns.mean() / expert
    assert 0.2 <= ratio <= 0.5, (ratio, expert)
    assert expert > 500  # a policy that learned to stand and hop, not a random one
    assert ds.num_transitions == 20_000 and ds.source == "generated:ars-seed0"
    assert ds.metadata["ref_max_score"] == pytest.approx(3234.3)
    md = minari.load_dataset("condt/generated/hopper/medium-v0")
    assert md.total_steps == 20_000 and md.total_episodes == ds.num_episodes
    ep = md[0]
    np.testing.assert_array_equal(ep.observations[:-1], ds.observations[: ds.episode_lengths[0]])
    assert md.recover_environment().spec.id == "Hopper-v5"
    loaded = load_dataset("hopper-medium")
    assert loaded.metadata["generator"] == "ars-d4rl-recipe" and loaded.metadata["seed"] == 0
    np.testing.assert_allclose(loaded.returns_to_go, ds.returns_to_go)


@pytest.mark.slow(reason="trains an ARS learner for 300k steps first (45 s): the fallback path")
def test_medium_replay_and_medium_expert_reuse_the_cached_learner(gen_home, hopper_medium):
    t0 = time.perf_counter()
    replay = generate("hopper-medium-replay", transitions=10_000, seed=0, **HOPPER_BUDGET)
    mixed = generate("hopper-medium-expert", transitions=10_000, seed=0, **HOPPER_BUDGET)
    assert time.perf_counter() - t0 < 30  # no retraining
    assert "from_cache" in replay.metadata["behaviour"] and "from_cache" in mixed.metadata["behaviour"]
    medium_ret = hopper_medium.metadata["policy_returns"]["medium"]
    # the learner's history starts from scratch: a wide spread of returns up to about medium
    assert replay.episode_returns.min() < 0.5 * medium_ret
    assert replay.num_transitions == 10_000
    # medium-expert: the first half medium rollouts, the second half expert rollouts
    half = np.searchsorted(mixed.episode_starts, 5_000)
    assert mixed.episode_returns[half + 1:].mean() > 1.5 * mixed.episode_returns[:half].mean()


@pytest.mark.slow(reason="trains an ARS learner for 300k steps first (45 s): the fallback path")
def test_generate_again_with_same_settings_returns_the_stored_dataset(gen_home, hopper_medium):
    t0 = time.perf_counter()
    again = generate("hopper-medium", transitions=20_000, seed=0, **HOPPER_BUDGET)
    assert time.perf_counter() - t0 < 5
    np.testing.assert_array_equal(again.observations, hopper_medium.observations)
    assert run_cli("data", "generate", "hopper-medium", "--transitions", "3000", "--ars-steps",
                   "300000", "--quiet") == 0  # new size: reuses the cached policies
    assert load_dataset("hopper-medium").num_transitions == 3000


def test_generated_atari_mixture_has_frames_and_a_spread_of_returns(gen_home):
    ds = generate("breakout", transitions=1500, seed=1, progress=False,
                  epsilons=(1.0, 0.02), max_episode_steps=600)
    assert ds.observations.shape == (1500, 84, 84) and ds.observations.dtype == np.uint8
    assert ds.frame_stack == 4 and ds.discrete and ds.act_dim == 4
    assert set(ds.metadata["episode_epsilons"]) <= {1.0, 0.02}
    md = minari.load_dataset("condt/generated/breakout/dqn-replay-1pct-v0")
    assert md.total_steps == 1500
    back = load_dataset("breakout")
    np.testing.assert_array_equal(back.observations, ds.observations)  # lossless (no JPEG)
    assert back.states(np.array([0, 10])).shape == (2, 4, 84, 84)


def test_generated_adroit_is_a_labelled_stand_in_with_a_75_25_mix(gen_home):
    ds = generate("pen", transitions=2000, seed=0, progress=False, ars_steps=8_000)
    assert ds.source == "generated:adroit-standin-ars-seed0"
    assert ds.metadata["stand_in"] is True and "NOT the paper" in ds.metadata["stand_in_note"]
    assert ds.metadata["mix_episodes"] == {"cloned": 15, "expert": 5}
    assert (ds.episode_lengths == 100).all()  # Pen: max_episode_steps=100
    assert minari.load_dataset("condt/generated/pen/mix-75-25-v0").spec.env_spec.max_episode_steps == 100
