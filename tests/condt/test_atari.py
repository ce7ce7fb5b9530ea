"""The discrete-action path end to end on a tiny generated Breakout dataset: Nature-CNN frames
stacked at sample time, cross-entropy, pre-training and parallel ConDT, sampled-action rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from condt.config import RunConfig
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
    trainer = Trainer(cfg, breakout)
    result = trainer.run()
    assert trainer.model.tokens_per_step == (3 if variant == "dt_rot" else 2)  # Atari reference Rot
    assert not trainer.cfg.eval.deterministic  # DT's Atari protocol samples actions
    last = result.evals[-1]
    assert last["eval/length_mean"] == 40 and np.isfinite(last["eval/return_mean"])
    assert np.isfinite(result.last_metrics["loss/dt"])
