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
