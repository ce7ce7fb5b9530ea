"""The CUDA tier (`pytest -m cuda`): a tiny run trains, evaluates, checkpoints and resumes on a
GPU with its dataset and batch draws on the device, its step never waits for the host, bf16 and
`torch.compile` train, and the same seed gives the same run. Skipped, saying why, where torch
sees no CUDA device (`condt.devices.CudaFacts.why_none`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from condt.config import VARIANTS, RunConfig
from condt.devices import CudaFacts
from condt.experiment import resolve_config
from condt.train import Trainer, TrainHooks, TrainingCancelled

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(
    not torch.cuda.is_available(), reason=f"needs a CUDA GPU: {CudaFacts.probe().why_none()}")]

TINY = {
    "device": "cuda", "model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 10,
    "model.dropout": 0.1, "train.batch_size": 32, "train.lr": 1e-3, "train.warmup_steps": 10,
    "train.log_every": 5, "train.pretrain_steps": 0, "contrastive.batch_size": 16,
    "contrastive.num_buckets": 16, "eval.episodes": 0, "eval.export_embeddings": False,
    "eval.similarity_probe_size": 8, "eval.similarity_every": 1000,
}


def _trainer(data, variant: str = "condt", steps: int = 60, **extra) -> Trainer:
    cfg = RunConfig(variant=variant, dataset="hopper-medium").with_overrides(
        {**TINY, "train.steps": steps, **extra})
    return Trainer(resolve_config(cfg, data), data)


def _losses(trainer: Trainer, **run) -> list[float]:
    rows: list[float] = []
    trainer.run(TrainHooks(on_metrics=lambda step, m: "loss/dt" in m and rows.append(m["loss/dt"])), **run)
    return rows


def test_a_tiny_run_trains_on_the_gpu_with_its_dataset_and_batches_there(hopper_small):
    from condt.data.device_samplers import DeviceDTBatchSampler, DeviceReturnBucketSampler

    trainer = _trainer(hopper_small, steps=150)
    assert trainer.device.type == "cuda" and trainer.runtime["device"].startswith("cuda")
    assert trainer.runtime["gpu"] == torch.cuda.get_device_name(trainer.device)
    assert isinstance(trainer.dt_sampler, DeviceDTBatchSampler)
    assert isinstance(trainer.con_sampler, DeviceReturnBucketSampler)
    batch = trainer.dt_sampler.sample()
    assert batch.states.is_cuda and batch.actions.is_cuda and batch.mask.is_cuda
    losses = _losses(trainer)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3]), losses


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_training_step_never_waits_for_the_host(hopper_small, variant, precision):
    """CUDA's sync debug mode raises at any host synchronisation: none in the step (sampling,
    forward, losses, backward, clipping, the optimizer); the losses come back as device tensors."""
    trainer = _trainer(hopper_small, variant, **{"train.precision": precision, "train.beta": 0.1})
    for _ in range(3):  # the first steps' one-time work (cuBLAS handles, the allocator)
        trainer.step()
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(5):
            out = trainer.step()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert out and all(v.is_cuda for v in out.values())


def test_bf16_trains_on_the_gpu_with_the_contrastive_loss_in_fp32(hopper_small):
    trainer = _trainer(hopper_small, steps=150, **{"train.precision": "bf16"})
    with torch.autocast("cuda", dtype=torch.bfloat16):
        l_con = trainer.contrastive_loss(trainer.con_sampler.sample())
    assert l_con.dtype == torch.float32
    losses = _losses(trainer)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3]), losses


def test_the_same_seed_gives_the_same_run_and_another_seed_another(hopper_small):
    a, b = _losses(_trainer(hopper_small, steps=30)), _losses(_trainer(hopper_small, steps=30))
    # equal up to the order of CUDA's parallel sums (its atomics are not ordered)
    np.testing.assert_allclose(a, b, rtol=1e-4)
    other = _losses(_trainer(hopper_small, steps=30, seed=1))
    assert not np.allclose(a, other, rtol=1e-3)


def test_a_run_checkpointed_and_resumed_on_the_gpu_continues_as_if_never_stopped(hopper_small, tmp_path):
    extra = {"train.log_every": 1, "train.checkpoint_every": 10}
    straight = _losses(_trainer(hopper_small, steps=20, **extra))
    first = _trainer(hopper_small, steps=20, **extra)
    with pytest.raises(TrainingCancelled):
        first.run(TrainHooks(should_stop=lambda: first.step_count >= 10), checkpoint_dir=tmp_path)
    resumed = _trainer(hopper_small, steps=20, **extra)
    resumed.load_checkpoint(tmp_path / "checkpoint.pt")
    assert resumed.step_count == 10
    rest = _losses(resumed, checkpoint_dir=tmp_path)
    np.testing.assert_allclose(rest, straight[10:], rtol=1e-4)  # the same draws and dropout masks
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert "torch_generator" in state["samplers"]["dt"] and state["cuda_rng"]
    # and a GPU checkpoint resumes on the CPU (its batches then drawn by the host samplers)
    saved = RunConfig.model_validate(state["config"]).with_overrides({"device": "cpu"})
    on_cpu = Trainer(resolve_config(saved, hopper_small), hopper_small)
    on_cpu.load_checkpoint(tmp_path / "checkpoint.pt")
    assert on_cpu.step_count == 20 and on_cpu.device.type == "cpu"


def test_the_policy_evaluates_on_the_gpu_and_its_logged_copy_acts_on_the_cpu(hopper_small):
    from condt.policy import Policy

    trainer = _trainer(hopper_small, "dt_rot", steps=20, **{"eval.episodes": 2, "eval.max_steps": 30})
    _losses(trainer)
    result = trainer.evaluate()
    assert len(result.returns) == 2 and np.isfinite(result.returns).all() and (result.lengths >= 1).all()
    policy = Policy.from_trainer(trainer)
    assert next(policy.parameters()).device.type == "cpu"
    context = {"states": np.zeros((2, 3, 11), np.float32), "actions": np.zeros((2, 3, 3), np.float32),
               "returns_to_go": np.full((2, 3), 3600.0, np.float32),
               "timesteps": np.tile(np.arange(3), (2, 1))}
    assert policy.act(**context).shape == (2, 3)


def test_compile_trains_on_the_gpu_as_the_eager_model_does(hopper_small):
    eager = _losses(_trainer(hopper_small, "dt", steps=20, **{"train.log_every": 1, "model.dropout": 0.0}))
    compiled = _trainer(hopper_small, "dt", steps=20, **{"train.log_every": 1, "model.dropout": 0.0,
                                                          "train.compile": True})
    assert compiled.forward is not compiled.model
    np.testing.assert_allclose(_losses(compiled), eager, rtol=2e-3)
