"""condt.throughput: the measured rates are real timings of the trainer, and `predict` prices a
run from them phase by phase."""

from __future__ import annotations

import pytest

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.throughput import Rates, measure, predict, rate_key, stand_in_dataset

TINY = {"model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 5, "train.steps": 60,
        "train.pretrain_steps": 20, "train.batch_size": 16, "train.log_every": 10,
        "contrastive.batch_size": 8, "contrastive.num_buckets": 8, "eval.episodes": 2,
        "eval.every": 30, "eval.max_steps": 40}


def _cfg(ds, variant="condt", **overrides):
    return resolve_config(RunConfig(variant=variant, dataset="hopper-medium").with_overrides(
        {**TINY, **overrides}), ds)


@pytest.mark.parametrize("variant", ["dt", "condt"])
def test_measure_times_every_phase_the_run_has(hopper_small, variant):
    cfg = _cfg(hopper_small, variant)
    rates = measure(cfg, threads=1, dataset=hopper_small)
    assert rates.main_step_s > 0 and rates.eval_step_s > 0 and rates.probe_s > 0 and rates.load_s > 0
    assert (rates.pretrain_step_s > 0) == (cfg.train.pretrain_steps > 0)
    assert rates.export_s > 0  # the t-SNE export is on by default
    assert Rates.from_json(rates.to_json()) == rates


def test_predict_counts_steps_evaluations_and_probes(hopper_small):
    rates = Rates(pretrain_step_s=0.01, main_step_s=0.1, eval_step_s=0.001, probe_s=0.5, export_s=2.0,
                  load_s=10.0, transitions=1_000_000, measured_at=0.0, machine="m")
    cfg = _cfg(hopper_small)  # 20 + 60 steps, 2 episodes at main steps 30 and 60, probes every 10
    parts = predict(cfg, rates, transitions=500_000, mean_episode_length=25.0)
    assert parts["start"] == pytest.approx(5.0)  # the load scales with the data's size
    assert parts["pretrain"] == pytest.approx(0.2)
    assert parts["main"] == pytest.approx(6.0)
    assert parts["eval"] == pytest.approx(2 * 2 * 25 * 0.001)
    assert parts["probes"] == pytest.approx((80 // 10 + 1) * 0.5 + 2.0)
    assert parts["total"] == pytest.approx(sum(v for k, v in parts.items() if k != "total"))
    # one evaluation at the end when eval.every does not divide the steps, capped episode length
    longer = _cfg(hopper_small, **{"train.steps": 70, "eval.every": 30})
    assert predict(longer, rates, 500_000, 1e6)["eval"] == pytest.approx(3 * 2 * 40 * 0.001)
    assert predict(longer, rates, 500_000, 25.0)["main"] == pytest.approx(7.0)


def test_the_rate_key_ignores_length_and_seed_but_not_the_shape(hopper_small):
    base = _cfg(hopper_small)
    assert rate_key(base, 1) == rate_key(_cfg(hopper_small, **{"train.steps": 999}), 1)
    assert rate_key(base, 1) == rate_key(base.model_copy(update={"seed": 3}), 1)
    assert rate_key(base, 1) != rate_key(base, 2)
    assert rate_key(base, 1) != rate_key(_cfg(hopper_small, **{"model.embed_dim": 64}), 1)
    assert rate_key(base, 1) != rate_key(_cfg(hopper_small, "dt"), 1)


def test_a_stand_in_dataset_times_a_kind_whose_data_is_missing():
    ds = stand_in_dataset("walker2d-medium", episodes=4, max_steps=30)
    assert ds.state_shape == (17,) and ds.act_dim == 6 and ds.num_transitions > 4
    with pytest.raises(ValueError, match="needs its dataset"):
        stand_in_dataset("breakout")
