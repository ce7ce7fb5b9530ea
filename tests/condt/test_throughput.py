"""condt.throughput: the measured rates are real timings of the trainer, and `predict` prices a
run from them phase by phase."""

from __future__ import annotations

import time

import numpy as np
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
    # Atari too: synthetic frames of the real shapes (below)
    assert stand_in_dataset("breakout").state_shape == (4, 84, 84)


def test_an_atari_stand_in_has_the_real_format_and_times_a_run():
    """Atari runs are priced on synthetic frames of the real shapes: 84x84 uint8 frames stacked
    4 at sample time, the game's number of actions, returns to bucket."""
    from condt.throughput import kind_shapes, synthetic_atari_dataset

    ds = stand_in_dataset("seaquest")
    assert ds.observations.dtype == np.uint8 and ds.observations.shape[1:] == (84, 84)
    assert ds.state_shape == (4, 84, 84) == kind_shapes("seaquest")[0]
    assert ds.discrete and ds.act_dim == 18 == kind_shapes("seaquest")[1]
    assert ds.num_episodes > 1 and len(np.unique(ds.returns_to_go)) > 8
    with pytest.raises(ValueError, match="not an Atari game"):
        synthetic_atari_dataset("hopper-medium")
    small = synthetic_atari_dataset("breakout", episodes=3, length=60)
    cfg = resolve_config(RunConfig(variant="condt", dataset="breakout").with_overrides({
        "model.embed_dim": 16, "model.n_layer": 1, "model.n_head": 1, "model.context_length": 4,
        "train.steps": 4, "train.pretrain_steps": 2, "train.batch_size": 2, "train.log_every": 2,
        "contrastive.batch_size": 2, "contrastive.num_buckets": 4, "eval.episodes": 1,
        "eval.max_steps": 5, "eval.export_embeddings": False}), small)
    rates = measure(cfg, threads=1, dataset=small)  # evaluated in the real ALE environment
    assert rates.main_step_s > 0 and rates.pretrain_step_s > 0 and rates.eval_step_s > 0


@pytest.mark.parametrize("dataset", ["hopper-medium", "halfcheetah-medium", "walker2d-medium"])
def test_the_cost_model_knows_each_environments_shapes(dataset):
    from condt.throughput import kind_shapes

    ds = stand_in_dataset(dataset, episodes=1, max_steps=5)
    assert kind_shapes(dataset) == (ds.state_shape, ds.act_dim)


def test_the_cost_model_scales_a_measured_kind_to_another_of_its_group(hopper_small):
    """Provisional rates: a kind not measured yet is priced from a measured one by FLOPs."""
    from condt.throughput import rate_group, scaled_rates, step_flops

    dt, condt = _cfg(hopper_small, "dt"), _cfg(hopper_small, "condt")
    big = _cfg(hopper_small, "dt", **{"train.batch_size": 32})
    f_dt, f_condt, f_big = step_flops(dt), step_flops(condt), step_flops(big)
    assert f_dt["pretrain"] == 0 < f_condt["pretrain"] and f_condt["main"] > 0
    assert f_big["main"] == pytest.approx(2 * f_dt["main"])  # twice the batch, twice the GEMMs
    assert f_big["eval"] == f_dt["eval"]  # an evaluation step is one window whatever B is
    assert rate_group(dt, 1) == rate_group(condt, 1) != rate_group(dt, 2)
    measured = Rates(pretrain_step_s=0.0, main_step_s=0.1, eval_step_s=0.001, probe_s=0.5, export_s=2.0,
                     load_s=10.0, transitions=600, measured_at=0.0, machine="m")
    bigger = scaled_rates(measured, f_dt, f_big)
    assert bigger.main_step_s == pytest.approx(0.2) and bigger.export_s == 2.0 and bigger.load_s == 10.0
    # DT has no pre-training: ConDT's is priced at DT's seconds per FLOP of its main step
    con = scaled_rates(measured, f_dt, f_condt)
    assert con.pretrain_step_s == pytest.approx(0.1 / f_dt["main"] * f_condt["pretrain"])
    assert con.pretrain_step_s > 0 and scaled_rates(measured, f_dt, f_dt) == measured


def test_a_slow_step_is_timed_fewer_times_within_the_phase_budget():
    from condt import throughput

    calls = []
    seconds = throughput._timed(lambda: (calls.append(1), time.sleep(0.05)), n=50, budget_s=0.2)
    # one warm-up, then timed calls until 0.2 s are spent (at least MIN_TIMED_STEPS)
    assert throughput.WARMUP_STEPS + throughput.MIN_TIMED_STEPS <= len(calls) <= 1 + 6
    assert seconds == pytest.approx(0.05, rel=0.5)
    calls.clear()
    throughput._timed(lambda: (calls.append(1), time.sleep(0.05)), n=50, budget_s=0.0)
    assert len(calls) == throughput.WARMUP_STEPS + throughput.MIN_TIMED_STEPS


def test_the_child_times_each_config_on_a_stand_in_and_the_export_only_where_it_runs(
        hopper_small, tmp_path, capsys):
    """`python -m condt.throughput`: one line per config, with its group, FLOPs and seconds; a
    config without the export (a quick probe) leaves the next one's export timed."""
    import json

    from condt.throughput import main

    files = []
    for i, export in enumerate((False, True)):
        cfg = _cfg(hopper_small, **{"eval.export_embeddings": export})
        files.append(tmp_path / f"{i}.json")
        files[-1].write_text(cfg.model_dump_json())
    assert main([str(f) for f in files]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["rates"]["export_s"] > 0 for r in rows] == [False, True]
    assert all(r["group"] == "gym|cpu|fp32|threads=1" and r["flops"]["main"] > 0 and r["seconds"] > 0
               for r in rows)
    assert rows[0]["rates"]["transitions"] < 100_000  # a stand-in, not the stored data
