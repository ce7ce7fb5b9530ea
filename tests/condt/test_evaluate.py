"""Batched evaluation returns the same episodes as one-at-a-time evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.train import Trainer

SMALL = {"model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 5, "train.steps": 20,
         "train.pretrain_steps": 0, "train.warmup_steps": 5, "train.log_every": 10,
         "train.batch_size": 16, "contrastive.batch_size": 8, "contrastive.num_buckets": 8,
         "eval.episodes": 6, "eval.max_steps": 60, "eval.export_embeddings": False}


@pytest.mark.parametrize("variant", ["dt", "dt_rot", "condt"])
def test_batched_and_sequential_evaluation_give_identical_returns(variant, hopper_small):
    cfg = RunConfig(variant=variant, dataset="hopper-medium").with_overrides(SMALL)
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run()
    batched = trainer.evaluate()
    sequential = trainer.evaluate(batched=False)
    assert trainer.cfg.eval.batched  # for that evaluation only
    assert batched.seeds == sequential.seeds
    np.testing.assert_array_equal(batched.lengths, sequential.lengths)
    np.testing.assert_allclose(batched.returns, sequential.returns, rtol=0, atol=1e-9)
    assert np.isfinite(batched.normalized).all()
    # different seeds give different episodes (the check above is not trivially true)
    assert len(set(np.round(batched.returns, 6))) > 1


def test_batch_invariance_holds_above_the_padding_threshold(hopper_small):
    """40 episodes at once: rows go unpadded from 40 down to 32, then padded."""
    cfg = RunConfig(variant="dt", dataset="hopper-medium").with_overrides(
        {**SMALL, "eval.episodes": 40, "eval.max_steps": 40})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run()
    batched = trainer.evaluate()
    sequential = trainer.evaluate(batched=False)
    np.testing.assert_array_equal(batched.returns, sequential.returns)


@pytest.mark.parametrize("variant, layers", [("dt", 2), ("dt", 1), ("dt_rot", 2), ("condt", 3)])
def test_the_token_and_first_block_caches_give_the_returns_of_recomputing_every_window(
        variant, layers, hopper_small):
    """Layout dt: each step's tokens (and, with 2+ blocks, the first block's q, k, v of them) are
    computed once, when the step arrives, instead of for every window that holds it; with 2+
    blocks, the first K steps (the window grows) run their new tokens alone through the blocks
    (`blocks.extend`). The same returns as the evaluation that recomputes every window, through
    several rolls of the buffers (40 steps, K 5), and the full forward never runs."""
    from dataclasses import replace

    import condt.evaluate as ev
    from condt.evaluate import PolicyInputs, evaluate
    from condt.models.fast import kernels

    cfg = RunConfig(variant=variant, dataset="hopper-medium").with_overrides(
        {**SMALL, "model.n_layer": layers, "eval.episodes": 0})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run()
    model, m, t = trainer.model, trainer.cfg.model, trainer.cfg.train
    assert model.tokens_are_per_step
    inputs = PolicyInputs(hopper_small.state_mean, hopper_small.state_std, t.state_norm_eps, t.rtg_scale,
                          m.context_length, m.max_ep_len,
                          bucket_edges=trainer.bucket_edges if variant == "dt_rot" else None)
    spec = replace(trainer.spec, env_kwargs={"terminate_when_unhealthy": False})  # 40 steps each
    calls, grown = [], []
    hook = model.register_forward_pre_hook(lambda mod, args: calls.append(1))
    real_extend = ev.extend
    ev.extend = lambda *a: grown.append(a[1].shape[1]) or real_extend(*a)
    try:
        cached = evaluate(model, spec, inputs, 6, 3600.0, seed=1, max_steps=40, cache=True)
        assert not calls  # every action came from the cached tokens
        if layers > 1 and kernels.available():  # steps 0..K-1 from their new tokens alone
            n = model.tokens_per_step
            assert grown == [n - 1] + [n] * (m.context_length - 1)
        else:
            assert not grown
        full = evaluate(model, spec, inputs, 6, 3600.0, seed=1, max_steps=40, cache=False)
        assert len(calls) == 40
    finally:
        hook.remove()
        ev.extend = real_extend
    np.testing.assert_array_equal(cached.lengths, full.lengths)
    assert (cached.lengths == 40).all()
    np.testing.assert_array_equal(cached.returns, full.returns)
    assert len(set(cached.returns.tolist())) == 6  # six different episodes


@pytest.mark.parametrize("deterministic", [True, False])
def test_lanes_give_the_returns_of_one_group(deterministic, hopper_small, monkeypatch):
    """Episodes split over forked processes (lanes) return the episodes of one batched group, bit
    for bit, in seed order: greedy and sampled actions, Hopper's termination on (episodes of
    different lengths), an uneven split (7 episodes over 3 lanes, each padded to `min_rows`).
    The lanes did run: two forks beside this process, and the result says three."""
    from condt import eval_lanes
    from condt.evaluate import PolicyInputs, evaluate

    forks, real_fork = [], eval_lanes._fork

    def counted_fork(job, threads):
        forks.append(threads)
        return real_fork(job, threads)

    monkeypatch.setattr(eval_lanes, "_fork", counted_fork)

    cfg = RunConfig(variant="dt", dataset="hopper-medium").with_overrides({**SMALL, "eval.episodes": 0})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run()
    m, t = trainer.cfg.model, trainer.cfg.train
    inputs = PolicyInputs(hopper_small.state_mean, hopper_small.state_std, t.state_norm_eps, t.rtg_scale,
                          m.context_length, m.max_ep_len)
    run = lambda lanes: evaluate(trainer.model, trainer.spec, inputs, 7, 3600.0, seed=2,  # noqa: E731
                                 max_steps=60, deterministic=deterministic, lanes=lanes)
    one = run(1)
    assert (one.lanes, len(forks)) == (1, 0)
    three = run(3)
    assert (three.lanes, len(forks)) == (3, 2)
    assert one.seeds == three.seeds
    np.testing.assert_array_equal(one.lengths, three.lengths)
    np.testing.assert_array_equal(one.returns, three.returns)
    assert len(set(one.returns.tolist())) == 7


def test_lanes_run_in_their_own_processes_and_report_their_errors():
    import os

    import torch

    from condt.eval_lanes import run_in_lanes

    threads = torch.get_num_threads()
    pids = run_in_lanes([os.getpid, os.getpid, lambda: (os.getpid(), torch.get_num_threads())])
    assert pids[0] == os.getpid() and len({pids[0], pids[1], pids[2][0]}) == 3
    assert pids[2][1] == max(1, threads // 3)  # each lane on its share of the threads
    assert torch.get_num_threads() == threads  # restored here

    def fails():
        raise ValueError("no such env")

    with pytest.raises(RuntimeError, match=r"lane 1 \(process \d+\) failed: ValueError: no such env"):
        run_in_lanes([lambda: 0, fails])
    with pytest.raises(RuntimeError, match="ended without a result.*eval.lanes=1"):
        run_in_lanes([lambda: 0, lambda: os._exit(3)])
    assert torch.get_num_threads() == threads


def test_lane_count_follows_the_threads_the_episodes_and_the_config(monkeypatch):
    import torch

    from condt.eval_lanes import lane_count

    monkeypatch.setenv("CONDT_EVAL_LANES", "1")  # no longer a setting: the config decides
    threads = torch.get_num_threads()
    assert lane_count("auto", 100, 32) == max(1, min(threads, 3))
    assert lane_count("auto", 40, 32) == 1  # a second lane would run padded rows
    assert lane_count(4, 100, 32) == 4 and lane_count(1, 100, 32) == 1
    assert lane_count(4, 3, 32) == 3  # never more lanes than episodes
    for bad in (0, -1, 1.5, True, None, "two"):
        with pytest.raises(ValueError, match="lanes must be a whole number"):
            lane_count(bad, 100)


def test_eval_lanes_is_a_config_field_that_is_auto_or_a_whole_number():
    assert RunConfig().eval.lanes == "auto"
    assert RunConfig().with_overrides({"eval.lanes": 2}).eval.lanes == 2
    assert RunConfig().flat()["eval.lanes"] == "auto"
    for bad in (0, -1, "two", 1.5):
        with pytest.raises(ValueError):
            RunConfig().with_overrides({"eval.lanes": bad})


def test_a_checkpoint_resumes_whatever_the_lanes_of_either_config(hopper_small, tmp_path):
    """How many lanes evaluate is how a run evaluates, not what it is (a trial takes 1 for 'auto')."""
    cfg = RunConfig(variant="dt", dataset="hopper-medium").with_overrides(
        {**SMALL, "train.steps": 2, "eval.episodes": 0})
    first = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    first.run(checkpoint_dir=tmp_path)
    again = Trainer(first.cfg.with_overrides({"eval.lanes": 1}), hopper_small)
    again.load_checkpoint(tmp_path / "checkpoint.pt")
    assert again.step_count == 2


def test_an_evaluation_reuses_the_envs_of_the_last_and_plays_the_same_episodes(hopper_small, monkeypatch):
    """The envs an evaluation gives back (`condt.envs.take_envs`) play the next evaluation's
    episodes, reset with its seeds, as new envs would: the same returns as with every env made
    anew, and no env is made the second time."""
    import condt.envs as envs

    cfg = RunConfig(variant="dt", dataset="hopper-medium").with_overrides(SMALL)
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run()
    monkeypatch.setattr(envs, "_POOL", {})
    first = trainer.evaluate(lanes=1)
    spec_kwargs = {"frame_stack": 1, "noop_max": 0, "max_episode_steps": trainer.cfg.eval.max_steps}
    assert envs.pooled(trainer.spec, **spec_kwargs) == trainer.cfg.eval.episodes
    made = []
    real = envs.make_env
    monkeypatch.setattr(envs, "make_env", lambda *a, **k: made.append(1) or real(*a, **k))
    again = trainer.evaluate(lanes=1)
    assert made == [] and envs.pooled(trainer.spec, **spec_kwargs) == trainer.cfg.eval.episodes
    np.testing.assert_array_equal(again.returns, first.returns)
    np.testing.assert_array_equal(again.lengths, first.lengths)
    monkeypatch.setattr(envs, "_POOL", {})  # every env new: still the same episodes
    np.testing.assert_array_equal(trainer.evaluate(lanes=1).returns, first.returns)
    assert len(made) == trainer.cfg.eval.episodes


def test_the_env_pool_keeps_a_bounded_number_of_envs_and_kinds(monkeypatch):
    import condt.envs as envs
    from condt.data.catalog import get_spec

    monkeypatch.setattr(envs, "_POOL", {})
    monkeypatch.setattr(envs, "POOL_MAX_ENVS", 3)
    monkeypatch.setattr(envs, "POOL_MAX_KINDS", 2)
    spec = get_spec("hopper-medium")
    made = envs.take_envs(spec, 5, max_episode_steps=10)
    closed = []
    for env in made:
        env.close = lambda e=env: closed.append(e)
    envs.give_back(spec, made, max_episode_steps=10)
    assert envs.pooled(spec, max_episode_steps=10) == 3 and len(closed) == 2  # the rest closed
    for steps in (20, 30):  # two more kinds: the oldest kind's envs are closed
        envs.give_back(spec, envs.take_envs(spec, 1, max_episode_steps=steps), max_episode_steps=steps)
    assert envs.pooled(spec, max_episode_steps=10) == 0 and len(closed) == 5
    assert envs.pooled(spec, max_episode_steps=20) == envs.pooled(spec, max_episode_steps=30) == 1
