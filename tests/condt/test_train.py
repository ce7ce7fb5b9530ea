"""The training loop on a small real dataset: every variant learns, ConDT's contrastive
objective separates return buckets, resume is exact, the LR schedules match the reference
code's (docs/fidelity.md item 8)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from condt import mlflow_names as names
from condt.config import VARIANTS, RunConfig
from condt.data.trajectories import OfflineDataset
from condt.experiment import resolve_config
from condt.state_probe import state_information_summary
from condt.train import Trainer, TrainHooks, learning_rates

TINY = {
    "model.embed_dim": 32, "model.n_layer": 1, "model.context_length": 10, "model.dropout": 0.0,
    "train.batch_size": 32, "train.lr": 1e-3, "train.warmup_steps": 10, "train.log_every": 5,
    "train.pretrain_steps": 0, "contrastive.batch_size": 16, "contrastive.num_buckets": 16,
    "eval.episodes": 0, "eval.export_embeddings": False, "eval.similarity_probe_size": 8,
}


def tiny(variant: str, steps: int, **extra) -> RunConfig:
    return RunConfig(variant=variant, dataset="hopper-medium", seed=0).with_overrides(
        {**TINY, "train.steps": steps, **extra})


class Recorder:
    def __init__(self):
        self.rows: list[tuple[int, dict]] = []

    def __call__(self, step, metrics):
        self.rows.append((step, dict(metrics)))

    def series(self, key):
        return [(s, m[key]) for s, m in self.rows if key in m]


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_trains_and_its_dt_loss_falls(variant, hopper_small):
    rec = Recorder()
    trainer = Trainer(resolve_config(tiny(variant, 150), hopper_small), hopper_small)
    trainer.run(TrainHooks(on_metrics=rec))
    losses = [v for _, v in rec.series("loss/dt")]
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3]), losses
    if variant in ("condt", "condt_wo_prod"):
        assert rec.series("loss/contrastive"), "parallel mode logs L_SimRCRL"


def test_condt_pretraining_separates_return_buckets(hopper_small):
    rec = Recorder()
    cfg = tiny("condt", 0, **{"train.pretrain_steps": 200, "train.pretrain_lr": 3e-3,
                              "contrastive.num_buckets": 8, "eval.similarity_probe_buckets": 8})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run(TrainHooks(on_metrics=rec))
    con = [v for _, v in rec.series("loss/contrastive")]
    assert np.mean(con[-5:]) < np.mean(con[:3]) - 0.1, con
    pos = dict(rec.series("similarity/positive"))
    neg = dict(rec.series("similarity/negative"))
    last = max(pos)
    assert pos[last] > neg[last] + 0.1, (pos[last], neg[last])
    assert pos[last] - neg[last] > pos[0] - neg[0]  # separation grew during pre-training


def test_resume_from_checkpoint_is_bit_identical(hopper_small, tmp_path):
    cfg = tiny("condt", 40, **{"train.log_every": 1, "train.checkpoint_every": 20,
                               "model.dropout": 0.1})
    straight = Recorder()
    Trainer(resolve_config(cfg, hopper_small), hopper_small).run(TrainHooks(on_metrics=straight))

    first = Recorder()
    t1 = Trainer(resolve_config(cfg, hopper_small), hopper_small)

    def stop_at_20():
        return t1.step_count >= 20

    from condt.train import TrainingCancelled

    with pytest.raises(TrainingCancelled):
        t1.run(TrainHooks(on_metrics=first, should_stop=stop_at_20), checkpoint_dir=tmp_path)
    resumed = Recorder()
    t2 = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    t2.load_checkpoint(tmp_path / "checkpoint.pt")
    assert t2.step_count == 20
    t2.run(TrainHooks(on_metrics=resumed), checkpoint_dir=tmp_path)
    want = {s: m for s, m in straight.rows if s > 20}
    got = {s: m for s, m in resumed.rows if s > 20}
    assert want.keys() == got.keys() and len(got) == 20
    for s in want:
        assert want[s]["loss/dt"] == got[s]["loss/dt"], s
        assert want[s]["loss/contrastive"] == got[s]["loss/contrastive"], s
    ref = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    ref.run(TrainHooks())
    for (k, a), b in zip(ref.model.state_dict().items(), t2.model.state_dict().values(), strict=True):
        assert torch.equal(a, b), k


def test_device_auto_is_resolved_where_the_run_trains_and_a_bad_device_is_refused(hopper_small):
    t = Trainer(resolve_config(tiny("dt", 2).with_overrides({"device": "auto"}), hopper_small), hopper_small)
    assert t.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert t.runtime["device"] == str(t.device) and t.cfg.device == "auto"  # the config keeps 'auto'
    assert t.runtime["device_reason"].startswith("auto: torch sees")  # and why, in the run's record
    with pytest.raises(ValueError, match="device 'gpu' is not a torch device: use 'cpu', 'cuda'"):
        RunConfig(device="gpu")


def test_checkpoints_carry_the_cuda_generators_where_cuda_is_present_and_load_on_any_device(
        hopper_small, tmp_path):
    """The CUDA RNG state is saved where the process has CUDA (None elsewhere), and restored; a
    GPU run's checkpoint resumes on a CPU-only machine (its CUDA state unused there) and a CPU
    run's on a GPU one, with the CPU generators and samplers exactly as saved."""
    cfg = resolve_config(tiny("condt", 4, **{"model.dropout": 0.1}), hopper_small)
    t1 = Trainer(cfg, hopper_small)
    t1.run(TrainHooks())
    saved = t1.state_dict()
    if torch.cuda.is_available():
        assert len(saved["cuda_rng"]) == torch.cuda.device_count()
    else:
        assert saved["cuda_rng"] is None
    # as a run on another device wrote it: its device in the config, a CUDA state where this
    # machine has none (and none where it has one)
    other = "cpu" if torch.cuda.is_available() else "cuda"
    foreign = {**saved, "config": {**saved["config"], "device": other},
               "cuda_rng": None if torch.cuda.is_available() else [torch.zeros(16, dtype=torch.uint8)]}
    torch.save(foreign, tmp_path / "checkpoint.pt")
    torch.manual_seed(12345)  # the generators elsewhere: the load must put them back
    t2 = Trainer(cfg, hopper_small)
    t2.load_checkpoint(tmp_path / "checkpoint.pt")
    assert torch.equal(torch.get_rng_state(), saved["torch_rng"])
    assert t2.dt_sampler.rng.bit_generator.state == saved["samplers"]["dt"]
    assert t2.con_sampler.rng.bit_generator.state == saved["samplers"]["contrastive"]
    assert t2.step_count == t1.step_count
    if torch.cuda.is_available():  # a GPU run's own checkpoint restores its CUDA generators
        torch.save(saved, tmp_path / "checkpoint.pt")
        torch.cuda.manual_seed_all(12345)
        t2.load_checkpoint(tmp_path / "checkpoint.pt")
        for state, want in zip(torch.cuda.get_rng_state_all(), saved["cuda_rng"], strict=True):
            assert torch.equal(state, want)


def test_learning_rate_schedules_paper_and_reference():
    from condt.presets import resolve

    paper = resolve(RunConfig(variant="condt", dataset="hopper-medium")).train
    assert paper.pretrain_steps == 100_000
    assert learning_rates(paper, 0) == (6e-3, 0.0)  # pre-training: embeddings at Pre-Train lr
    emb, other = learning_rates(paper, 100_000 + 20_000)
    assert other == pytest.approx(1e-4) and emb == pytest.approx(1e-5)  # slowed embeddings
    assert learning_rates(paper, 100_000)[1] == pytest.approx(1e-4 / 10_000)  # warmup

    ref = resolve(RunConfig(variant="condt", dataset="hopper-medium", fidelity="reference")).train
    # the code's LambdaLR is never stepped during pre-training: 6e-3 x 1/10000 (docs/fidelity.md item 8)
    assert learning_rates(ref, 5)[0] == pytest.approx(0.00603217 / 10_000)
    assert learning_rates(ref, 100_000)[0] == pytest.approx(1e-4)  # the manual reset, one step
    assert learning_rates(ref, 100_000 + 50_000)[0] == pytest.approx(0.00603217)  # then up to 6e-3
    assert ref.beta_after_pretrain == pytest.approx(0.1) and paper.beta_after_pretrain == 0.0
    # a short budget scales warmup_steps; the code's pre-training lr stays its ~6e-7
    short = resolve(RunConfig(variant="condt", dataset="hopper-medium", fidelity="reference")
                    .with_overrides({"train.warmup_steps": 300, "train.pretrain_steps": 3000})).train
    assert learning_rates(short, 5)[0] == pytest.approx(0.00603217 / 10_000)
    assert learning_rates(short, 3000 + 299)[1] == pytest.approx(1e-4)  # main warmup: 300 steps
    unset = short.model_copy(update={"pretrain_warmup_steps": None})
    assert learning_rates(unset, 5)[0] == pytest.approx(0.00603217 / 300)


def test_pretraining_updates_only_the_embedding_layers(hopper_small):
    cfg = tiny("condt", 0, **{"train.pretrain_steps": 5})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    trainer.run(TrainHooks())
    emb = {id(p) for p in trainer.model.embedding_parameters()}
    changed = {n for n, p in trainer.model.named_parameters() if not torch.equal(p, before[n])}
    for n, p in trainer.model.named_parameters():
        if id(p) not in emb:
            assert n not in changed, f"{n} changed during pre-training"
    assert changed, "pre-training changed nothing"


def test_the_frozen_return_ablation_keeps_z_g_through_pre_training_and_trains_it_after(
        hopper_small):
    cfg = tiny("condt", 3, **{"train.pretrain_steps": 5, "train.pretrain_freeze_return": True})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    z_g = dict(trainer.model.embed_return.named_parameters())
    before = {n: p.detach().clone() for n, p in z_g.items()}
    state = {n: p.detach().clone() for n, p in trainer.model.embed_state.named_parameters()}
    for _ in range(5):
        trainer.step()
    assert all(torch.equal(p, before[n]) for n, p in z_g.items()), "z_g moved in pre-training"
    assert any(not torch.equal(p, state[n])
               for n, p in trainer.model.embed_state.named_parameters()), "e_s did not train"
    trainer.step()  # the main phase: z_g trains again
    assert any(not torch.equal(p, before[n]) for n, p in z_g.items())
    # without the ablation the same pre-training moves z_g
    plain = Trainer(resolve_config(tiny("condt", 0, **{"train.pretrain_steps": 5}), hopper_small),
                    hopper_small)
    start = {n: p.detach().clone() for n, p in plain.model.embed_return.named_parameters()}
    for _ in range(5):
        plain.step()
    assert any(not torch.equal(p, start[n]) for n, p in plain.model.embed_return.named_parameters())


@pytest.mark.parametrize("loss", ["sim_rcrl", "ntxent"])
def test_the_contrastive_loss_is_computed_in_fp32_under_bf16_autocast(hopper_small, loss):
    from condt.losses import ntxent, sim_rcrl

    cfg = tiny("condt", 1, **{"train.precision": "bf16", "contrastive.loss": loss,
                              "contrastive.temperature": 0.1})
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    batch = trainer.con_sampler.sample()
    C, m = batch.states.shape[:2]
    c = trainer.cfg.contrastive
    with torch.autocast("cpu", dtype=torch.bfloat16):
        actual = trainer.contrastive_loss(batch)
        z = trainer.model.state_action_latent(batch.states.reshape(C * m, -1),
                                              batch.actions.reshape(C * m, -1),
                                              batch.returns_to_go.reshape(C * m))
    z = z.float().reshape(C, m, -1)  # the bf16 latents, then the loss in fp32
    if loss == "sim_rcrl":
        expected = sim_rcrl(z[:, 0], z[:, 1], c.temperature, c.similarity, c.reduction)
    else:
        expected = ntxent(z.reshape(C * m, -1), batch.labels.repeat_interleave(m), c.temperature)
    assert actual.dtype == torch.float32
    assert abs(actual.item() - expected.item()) < 1e-5 * max(1.0, abs(expected.item()))


def test_the_trainer_takes_only_a_resolved_config_and_says_how_to_get_one(hopper_small):
    with pytest.raises(ValueError, match="resolve_config"):
        Trainer(tiny("dt", 10), hopper_small)
    resolved = resolve_config(tiny("dt", 10), hopper_small)
    assert resolved.unresolved() == [] and resolved.train.total_steps == 10
    assert resolve_config(resolved, hopper_small) == resolved  # nothing left to fill


def test_the_state_probe_is_logged_at_init_after_pretraining_and_at_every_evaluation(hopper_small):
    cfg = tiny("condt", 20, **{"train.pretrain_steps": 10, "eval.episodes": 1, "eval.every": 10,
                               "eval.max_steps": 20, "eval.state_probe_size": 400})
    rec = Recorder()
    trainer = Trainer(resolve_config(cfg, hopper_small), hopper_small)
    trainer.run(TrainHooks(on_metrics=rec))
    steps = [s for s, _ in rec.series(names.PROBE_STATE_R2)]
    assert steps == [0, 10, 20, 30]  # init, end of pre-training, both evaluations
    assert {"probe/return_r2", "probe/action_r2"} <= {k for _, m in rec.rows for k in m}
    first = rec.series(names.PROBE_STATE_R2)[0][1]
    assert 0.2 < first <= 1.0  # a random linear embedding keeps the state linearly readable


def _gaussian_states(episodes: int, length: int) -> OfflineDataset:
    """Hopper-shaped steps with standard normal states (no heavy tails: the interval then
    measures the readers, not a few outlying trajectories) and returns spread over episodes."""
    rng = np.random.default_rng(0)
    n = episodes * length
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    rewards = np.repeat(rng.uniform(0.0, 5.0, size=episodes), length).astype(np.float32)
    return OfflineDataset(name="hopper-medium", env_id="Hopper-v5", observations=obs,
                          actions=np.tanh(obs[:, :3]), rewards=rewards,
                          episode_starts=np.arange(episodes) * length,
                          episode_lengths=np.full(episodes, length), source="test:gaussian")


def test_the_probe_tells_a_state_hidden_by_a_scale_per_bucket_from_a_state_erased():
    """State tokens multiplied by a fixed random positive scale per return bucket (DT+Rot's
    per-bucket matrices set to I, then to c_b I): a linear read-out of the GPT's input loses
    much of the state, the non-linear reader of the token before LayerNorm keeps all of it, and
    no loss is flagged."""
    data = _gaussian_states(episodes=200, length=20)
    cfg = resolve_config(tiny("dt_rot", 10, **{"eval.state_probe_size": 1500}), data)
    trainer = Trainer(cfg, data)
    rotations = trainer.model.rotations
    eye = torch.eye(rotations.shape[-1], dtype=rotations.dtype)
    with torch.no_grad():
        rotations.copy_(eye.expand_as(rotations))
    before = trainer.state_information()
    gen = torch.Generator().manual_seed(0)
    scale = torch.exp(torch.empty(len(rotations), dtype=rotations.dtype).uniform_(-3, 3, generator=gen))
    with torch.no_grad():
        rotations.copy_(scale[:, None, None] * eye)
    after = trainer.state_information()
    post, pre = names.probe_state("post", "linear"), names.probe_state("pre", "knn")
    assert after[post + "_hi"] < before[post + "_lo"] and after[post] < before[post] - 0.1
    assert after[pre] == pytest.approx(before[pre], abs=1e-6) and after[pre] > 0.5
    assert after[names.probe_state("pre", "bucket")] > after[names.probe_state("pre", "linear")]
    # shuffled targets: nothing to read (a k-neighbour mean of random targets scores about -1/k)
    nulls = [names.probe_state(t, r, "null") for t in ("pre", "post") for r in ("linear", "knn")]
    assert all(after[name] < 0.1 for name in nulls)
    summary = state_information_summary({k: [(0, before[k]), (10, after[k])] for k in before}, 0)
    assert summary["lost"] is None and summary["hidden"] is True
    assert summary["readers"]["post_linear"]["fell"] == "training"


def test_the_state_probe_reads_the_state_token_and_sees_a_state_erased():
    ds = _gaussian_states(episodes=60, length=20)
    cfg = resolve_config(tiny("dt", 10, **{"eval.state_probe_size": 1200}), ds)
    trainer = Trainer(cfg, ds)
    before = trainer.state_information()
    assert before[names.PROBE_STATE_R2] > 0.3 and before["probe/action_r2"] > 0.3
    with torch.no_grad():  # the state embedding keeps only its bias: no state left in the token
        trainer.model.embed_state.weight.zero_()
    after = trainer.state_information()
    # (below 0: the timestep embedding left in the token does not generalise across steps)
    readers = [names.probe_state(tok, rd) for tok in ("pre", "post") for rd in ("linear", "knn")]
    assert all(after[name] < 0.05 for name in readers)
    summary = state_information_summary({k: [(0, before[k]), (10, after[k])] for k in before}, 0)
    assert summary["lost"] == "training" and "lost in training" in summary["message"]
    assert after["probe/action_r2"] == pytest.approx(before["probe/action_r2"], abs=1e-9)
    # the tokens are the GPT's input: equal to what forward feeds the transformer
    idx = np.arange(5)
    tok = trainer.step_tokens(idx)
    x = trainer.model.input_tokens(
        trainer.states(idx)[:, None], torch.from_numpy(ds.actions[idx]).float()[:, None],
        torch.from_numpy(ds.returns_to_go[idx] / np.float32(cfg.train.rtg_scale))[:, None],
        torch.from_numpy(ds.timesteps[idx])[:, None])
    assert torch.allclose(tok["state"], x[:, trainer.model.state_token_index].float())


def _device_sampled(variant: str, steps: int, data, **extra) -> Trainer:
    """A trainer whose batches are drawn by the device samplers (what a GPU runs), here on the CPU."""
    return Trainer(resolve_config(tiny(variant, steps, **extra), data), data, device_samplers=True)


def test_batches_drawn_by_the_device_samplers_train_as_well(hopper_small):
    from condt.data.device_samplers import DeviceDTBatchSampler, DeviceReturnBucketSampler

    rec = Recorder()
    trainer = _device_sampled("condt", 150, hopper_small, **{"eval.similarity_every": 1000})
    assert isinstance(trainer.dt_sampler, DeviceDTBatchSampler)
    assert isinstance(trainer.con_sampler, DeviceReturnBucketSampler)
    trainer.run(TrainHooks(on_metrics=rec))
    losses = [v for _, v in rec.series("loss/dt")]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3]), losses
    assert rec.series("loss/contrastive")


def test_a_run_on_the_device_samplers_resumes_bit_identically(hopper_small, tmp_path):
    """Their generator states go into the checkpoint (what a GPU run resumes from)."""
    from condt.train import TrainingCancelled

    extra = {"train.log_every": 1, "train.checkpoint_every": 10, "model.dropout": 0.1,
             "eval.similarity_every": 1000}
    straight = Recorder()
    _device_sampled("dt_rot", 20, hopper_small, **extra).run(TrainHooks(on_metrics=straight))
    t1 = _device_sampled("dt_rot", 20, hopper_small, **extra)
    with pytest.raises(TrainingCancelled):
        t1.run(TrainHooks(should_stop=lambda: t1.step_count >= 10), checkpoint_dir=tmp_path)
    resumed = Recorder()
    t2 = _device_sampled("dt_rot", 20, hopper_small, **extra)
    t2.load_checkpoint(tmp_path / "checkpoint.pt")
    t2.run(TrainHooks(on_metrics=resumed))
    want = {s: m["loss/dt"] for s, m in straight.rows if s > 10 and "loss/dt" in m}
    got = {s: m["loss/dt"] for s, m in resumed.rows if s > 10 and "loss/dt" in m}
    assert len(got) == 10 and got == want


def test_a_checkpoint_of_the_other_sampler_kind_resumes_and_says_its_batches_differ(hopper_small, tmp_path,
                                                                                caplog):
    import logging

    host = Trainer(resolve_config(tiny("condt", 4), hopper_small), hopper_small)
    host.run(TrainHooks(), checkpoint_dir=tmp_path)
    device = _device_sampled("condt", 4, hopper_small)
    with caplog.at_level(logging.WARNING, logger="condt.train"):
        device.load_checkpoint(tmp_path / "checkpoint.pt")
    assert device.step_count == 4 and "drawn by the other kind of sampler" in caplog.text
    assert torch.equal(device.model.embed_state.weight, host.model.embed_state.weight)


def test_compile_is_off_by_default_and_a_checkpoint_resumes_with_it_either_way(hopper_small, tmp_path):
    cfg = resolve_config(tiny("dt", 2), hopper_small)
    assert cfg.train.compile is False
    t1 = Trainer(cfg, hopper_small)
    assert t1.forward is t1.model
    t1.run(TrainHooks(), checkpoint_dir=tmp_path)
    compiled = Trainer(cfg.with_overrides({"train.compile": True}), hopper_small)
    assert compiled.forward is not compiled.model  # compiled lazily, at its first call
    compiled.load_checkpoint(tmp_path / "checkpoint.pt")  # how it runs, not what: it resumes
    assert compiled.step_count == 2
