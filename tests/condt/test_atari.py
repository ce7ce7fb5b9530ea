"""The discrete-action path end to end on a tiny generated Breakout dataset: Nature-CNN frames
stacked at sample time, cross-entropy, pre-training and parallel ConDT, sampled-action rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.models.fast import capability
from condt.train import Trainer


@pytest.fixture(scope="module")
def breakout(condt_home):
    from condt.data.generators import generate

    return generate("breakout", transitions=3000, seed=0, progress=False)


@pytest.mark.parametrize("variant", ["dt_rot", "condt"])
def test_atari_variants_train_and_roll_out(breakout, variant):
    assert breakout.frame_stack == 4 and breakout.observations.dtype == np.uint8
    cfg = RunConfig(variant=variant, dataset="breakout", fidelity="reference").with_overrides({
        "model.embed_dim": 32, "model.n_layer": 1, "model.n_head": 2, "model.context_length": 5,
        "train.steps": 6, "train.pretrain_steps": 2, "train.batch_size": 4,
        "contrastive.batch_size": 4, "eval.episodes": 2, "eval.max_steps": 40, "train.log_every": 2})
    trainer = Trainer(resolve_config(cfg, breakout), breakout)
    result = trainer.run()
    assert trainer.model.tokens_per_step == (3 if variant == "dt_rot" else 2)  # Atari reference Rot
    assert not trainer.cfg.eval.deterministic  # DT's Atari protocol samples actions
    last = result.evals[-1]
    assert last["eval/length_mean"] == 40 and np.isfinite(last["eval/return_mean"])
    assert np.isfinite(result.last_metrics["loss/dt"])


# -- the Atari DT as the original code builds it (docs/fidelity.md items 32-37) ----------------
TINY_ATARI = {"model.embed_dim": 32, "model.n_layer": 1, "model.n_head": 2, "model.context_length": 5,
              "model.dropout": 0.0, "train.steps": 2, "train.pretrain_steps": 0, "train.batch_size": 4,
              "contrastive.batch_size": 4, "eval.episodes": 1, "train.log_every": 1}


def _atari_trainer(breakout, variant="dt", fidelity="paper", **extra):
    cfg = RunConfig(variant=variant, dataset="breakout", fidelity=fidelity).with_overrides(
        {**TINY_ATARI, **extra})
    return Trainer(resolve_config(cfg, breakout), breakout)


@pytest.mark.parametrize("fidelity", ["paper", "reference"])
def test_the_atari_dt_has_mingpt_positions_no_input_layernorm_and_a_head_without_bias(breakout, fidelity):
    model = _atari_trainer(breakout, fidelity=fidelity).model
    assert model.layout == "mingpt"
    assert not hasattr(model, "embed_timestep") and not hasattr(model, "embed_ln")
    assert tuple(model.pos_emb.shape) == (5 * 3, 32) and not model.pos_emb.any()
    assert model.global_pos_emb.shape[0] == int(breakout.timesteps.max()) + 1
    assert not model.global_pos_emb.any()
    assert model.predict_action.bias is None


def test_mingpt_positions_read_only_the_window_start_and_count_from_the_first_real_step(breakout):
    import torch

    model = _atari_trainer(breakout).model.eval()
    with torch.no_grad():  # non-zero tables, as after training
        model.pos_emb.normal_()
        model.global_pos_emb.normal_()
    g = torch.Generator().manual_seed(0)
    states = torch.rand(2, 5, 4, 84, 84, generator=g)
    actions = torch.randint(0, model.act_dim, (2, 5), generator=g)
    rtg = torch.rand(2, 5, generator=g)
    ts = torch.tensor([[7, 8, 9, 10, 11], [20, 21, 22, 23, 24]])
    with torch.no_grad():
        out = model(states, actions, rtg, ts)
        later = ts.clone()
        later[:, 1:] += 100  # only the window's first timestep enters
        assert torch.equal(model(states, actions, rtg, later), out)
        shifted = ts + 1
        assert not torch.allclose(model(states, actions, rtg, shifted), out)
        # a window left-padded by 2 steps predicts its real steps as the 3-step window does
        mask = torch.tensor([[False, False, True, True, True]] * 2)
        padded = model(states, actions, rtg, ts, mask=mask)[:, 2:]
        short = model(states[:, 2:], actions[:, 2:], rtg[:, 2:], ts[:, 2:])
        assert torch.allclose(padded, short, atol=1e-5)


def test_the_atari_timestep_table_ends_at_the_datasets_longest_episode(breakout):
    trainer = _atari_trainer(breakout)
    assert trainer.cfg.model.max_ep_len == int(breakout.timesteps.max()) + 1  # not 27,000 rows


def test_atari_totals_are_exact_from_the_stored_datasets_facts(breakout):
    """The service resolves at submission from the facts alone: the same config as from the data."""
    from condt.data.registry import dataset_facts

    cfg = RunConfig(variant="condt", dataset="breakout")
    from_facts = resolve_config(cfg, dataset_facts("breakout"))
    assert from_facts == resolve_config(cfg, breakout)
    # Table 5: 10 epochs of (transitions / B) steps, plus Breakout's 2,000 pre-training steps
    assert from_facts.train.total_steps == 10 * (breakout.num_transitions // 128) + 2_000


def test_the_reference_atari_batches_weigh_trajectories_by_length_as_its_shuffled_steps_do(breakout):
    trainer = _atari_trainer(breakout, fidelity="reference")
    assert trainer.cfg.train.trajectory_sampling == "length"
    lengths = breakout.episode_lengths[trainer.dt_sampler.keep].astype(float)
    assert np.allclose(trainer.dt_sampler.p, lengths / lengths.sum())


def test_a_contrastive_batch_cut_by_the_data_is_warned_about_and_recorded(breakout, caplog):
    import logging

    with caplog.at_level(logging.WARNING, logger="condt.train"):
        # eval.max_steps: the one evaluation episode ends there, not at Breakout's 27,000-step horizon
        trainer = _atari_trainer(breakout, "condt", **{"contrastive.batch_size": 64,
                                                       "contrastive.num_buckets": 64,
                                                       "eval.max_steps": 40})
    got = trainer.runtime["contrastive_batch_size"]
    assert got == trainer.con_sampler.B < 64
    assert f"contrastive.batch_size 64 cut to {got}" in caplog.text
    seen = []
    trainer.run(__import__("condt.train", fromlist=["TrainHooks"]).TrainHooks(on_start=seen.append))
    facts = {"device", "device_reason", "cpu_kernels", "contrastive_batch_size", "linear_kernel", "cpu",
             "cpu_isa", "bf16_native"}
    if seen[0]["linear_kernel"] == "onednn_fused":
        facts |= {"input_grad_kernel", "weight_grad_kernel"}
    if capability.probe().generation:  # "family F model M" where /proc/cpuinfo says it
        facts.add("cpu_generation")
    assert seen == [trainer.runtime] and set(seen[0]) - {"onednn_max_cpu_isa"} == facts


RSS_SCRIPT = """
import json, resource, sys
from condt.config import RunConfig
from condt.data.registry import load_dataset
from condt.experiment import resolve_config
from condt.train import Trainer
cfg = RunConfig(variant=sys.argv[1], dataset="breakout").with_overrides(json.loads(sys.argv[2]))
ds = load_dataset("breakout")
trainer = Trainer(resolve_config(cfg, ds), ds)
trainer.run()
result = trainer.evaluate()
print(json.dumps({"lengths": result.lengths.tolist(), "horizon": trainer.spec.max_ep_len,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


@pytest.mark.slow(reason="plays four Breakout episodes at the full 27,000-step horizon in a subprocess")
def test_breakout_trains_then_evaluates_four_episodes_to_their_end_at_the_full_horizon_in_bounded_memory(
        breakout, condt_home):
    import json
    import os
    import subprocess
    import sys

    overrides = {**TINY_ATARI, "eval.episodes": 4, "eval.every": 0}  # eval.max_steps left unset
    proc = subprocess.run([sys.executable, "-c", RSS_SCRIPT, "dt", json.dumps(overrides)],
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "CONDT_HOME": str(condt_home)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["horizon"] >= 27_000
    assert len(out["lengths"]) == 4 and min(out["lengths"]) < out["horizon"]  # ended by the game
    # a whole-horizon float32 history alone would be 4 x 27,029 x 4x84x84 x 4 B = 12 GB
    assert out["peak_rss_mb"] < 2048, out


def test_atari_evaluation_embeds_each_frame_once_and_plays_the_same_episodes_as_recomputing(breakout):
    """The frame-embedding cache beside the rolling window: the same sampled episodes for the same
    seeds as the evaluation that runs the Nature CNN over every window, with about K times fewer
    frames through the CNN."""
    from condt.evaluate import PolicyInputs, evaluate

    trainer = _atari_trainer(breakout, **{"train.steps": 4})
    trainer.run()
    model, m, t = trainer.model, trainer.cfg.model, trainer.cfg.train
    inputs = PolicyInputs(breakout.state_mean, breakout.state_std, t.state_norm_eps, t.rtg_scale,
                          m.context_length, m.max_ep_len, frames=True)
    frames = []
    hook = model.embed_state.register_forward_hook(
        lambda mod, args, out: frames.append(out.shape[:-1].numel()))
    runs = {}
    try:
        for cache in (True, False):
            frames.clear()
            # min_rows 5: the 5 episodes unpadded (the CNN over 32 padded rows per window is slow)
            runs[cache] = (evaluate(model, trainer.spec, inputs, 5, 90.0, seed=3, deterministic=False,
                                    max_steps=200, cache=cache, min_rows=5), sum(frames))
    finally:
        hook.remove()
    (cached, n_cached), (full, n_full) = runs[True], runs[False]
    np.testing.assert_array_equal(cached.lengths, full.lengths)
    np.testing.assert_array_equal(cached.returns, full.returns)
    assert len(set(cached.lengths.tolist())) > 1  # sampled episodes that differ: not trivially equal
    assert n_full > (m.context_length - 1) * n_cached, (n_full, n_cached)
