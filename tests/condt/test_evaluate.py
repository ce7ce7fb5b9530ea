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
    trainer.cfg = trainer.cfg.with_overrides({"eval.batched": False})
    sequential = trainer.evaluate()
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
    trainer.cfg = trainer.cfg.with_overrides({"eval.batched": False})
    sequential = trainer.evaluate()
    np.testing.assert_array_equal(batched.returns, sequential.returns)


@pytest.mark.parametrize("variant, layers", [("dt", 2), ("dt", 1), ("dt_rot", 2), ("condt", 3)])
def test_the_token_and_first_block_caches_give_the_returns_of_recomputing_every_window(
        variant, layers, hopper_small):
    """Layout dt: each step's tokens (and, with 2+ blocks, the first block's q, k, v of them) are
    computed once, when the step arrives, instead of for every window that holds it. The same
    returns as the evaluation that recomputes every window, through several rolls of the buffers
    (40 steps, K 5), and the full forward never runs."""
    from dataclasses import replace

    from condt.evaluate import PolicyInputs, evaluate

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
    calls = []
    hook = model.register_forward_pre_hook(lambda mod, args: calls.append(1))
    try:
        cached = evaluate(model, spec, inputs, 6, 3600.0, seed=1, max_steps=40, cache=True)
        assert not calls  # every action came from the cached tokens
        full = evaluate(model, spec, inputs, 6, 3600.0, seed=1, max_steps=40, cache=False)
        assert len(calls) == 40
    finally:
        hook.remove()
    np.testing.assert_array_equal(cached.lengths, full.lengths)
    assert (cached.lengths == 40).all()
    np.testing.assert_array_equal(cached.returns, full.returns)
    assert len(set(cached.returns.tolist())) == 6  # six different episodes
