"""The presets hold the paper's Tables 4-6 and fill only the fields a user left unset.

The numbers below are copied from the paper's text (Tables 2-6, §5.1, App. 3), not from
condt/presets.py, so a wrong transcription there fails here.
"""

from __future__ import annotations

import itertools

import pytest

from condt.config import FIDELITIES, VARIANTS, RunConfig
from condt.data.catalog import DATASETS, get_spec
from condt.presets import PRESETS, Trial, defaults, resolve


def paper(dataset: str, variant: str = "condt", **kw) -> RunConfig:
    return resolve(RunConfig(dataset=dataset, variant=variant), **kw)


def reference(dataset: str, variant: str = "condt", **kw) -> RunConfig:
    return resolve(RunConfig(dataset=dataset, variant=variant, fidelity="reference"), **kw)


# -- Table 4: N. Layers, N. Heads, K, Dropout ---------------------------------------------------

@pytest.mark.parametrize("dataset, layers, heads, k", [
    ("hopper-medium", 3, 1, 20), ("walker2d-medium-expert", 3, 1, 20),
    ("breakout", 6, 8, 30), ("pong", 6, 8, 30),
    ("pen", 3, 1, 5), ("relocate", 3, 1, 5),
])
def test_table4_gpt_config(dataset, layers, heads, k):
    for cfg in (paper(dataset), reference(dataset)):
        m = cfg.model
        assert (m.n_layer, m.n_head, m.context_length, m.dropout) == (layers, heads, k, 0.1)


# -- Table 5 (Atari): Pre-Train, Scaled g_t, |s_a|, Pre-Train lr, Main lr, B, B_C, β, τ -----------

@pytest.mark.parametrize("game, pretrain, scaled, s_a, batch, batch_c, beta, target", [
    ("breakout", True, False, 64, 128, 32, None, 90.0),
    ("qbert", False, True, 64, 128, 32, 0.1, 14000.0),
    ("pong", True, False, 256, 512, 64, None, 20.0),
    ("seaquest", False, True, 64, 128, 32, 0.1, 1150.0),
])
def test_table5_atari(game, pretrain, scaled, s_a, batch, batch_c, beta, target):
    cfg = paper(game)
    t, c = cfg.train, cfg.contrastive
    assert cfg.eval.target_return == target  # Table 2's "Target g_t"
    assert (t.pretrain_steps > 0) == pretrain
    assert t.rtg_scale == (target if scaled else 1.0)  # "scale g_t by the maximum target returns"
    assert cfg.model.compress_dim == s_a
    assert (t.lr, t.pretrain_lr) == (6e-4, 6e-4)
    assert (t.batch_size, c.batch_size, c.temperature) == (batch, batch_c, 0.1)
    assert t.beta == (beta if beta is not None else 0.1)  # β of parallel training
    if pretrain:
        assert t.beta_after_pretrain == 0.0  # β ✗ in the pre-trained rows


def test_atari_epochs_are_the_training_set_over_the_batch_size():
    # App. 3: 10 epochs; "the iterations is roughly the size of the training set ... / batch size"
    cfg = paper("pong", num_transitions=500_000)
    assert cfg.eval.every == 500_000 // 512 and cfg.train.steps == 10 * (500_000 // 512)
    assert paper("breakout").train.steps == 10 * (500_000 // 128)  # size unknown: the 1 % subset


# -- Table 6 (gym) -------------------------------------------------------------------------------

@pytest.mark.parametrize("dataset, pretrain, s_a, beta", [
    ("hopper-medium", True, 50, None),
    ("halfcheetah-medium", False, 50, 0.01),
    ("walker2d-medium", True, 50, None),
    *[(f"{env}-{q}", True, 128, None)
      for q in ("medium-replay", "medium-expert") for env in ("hopper", "halfcheetah", "walker2d")],
])
def test_table6_gym(dataset, pretrain, s_a, beta):
    cfg = paper(dataset)
    t, c = cfg.train, cfg.contrastive
    target = {"hopper": 3600.0, "halfcheetah": 12000.0, "walker2d": 5000.0}[dataset.split("-")[0]]
    assert cfg.eval.target_return == target  # paper §5.1
    assert (t.pretrain_steps > 0) == pretrain
    assert t.rtg_scale == target  # Scaled g_t ✓ in every row (DT+Prod and ConDT)
    assert cfg.model.compress_dim == s_a
    assert (t.lr, t.pretrain_lr) == (1e-4, 6e-3)
    assert (t.batch_size, c.batch_size, c.temperature) == (64, 64, 0.1)
    assert t.beta == (beta if beta is not None else 0.1)
    # App. 3: 10 epochs of 10k iterations
    assert (t.steps, cfg.eval.every) == (100_000, 10_000)


def test_adroit_targets_and_epochs():
    # Table 3 targets; App. 3: 10 epochs of 5k iterations
    for task, target in {"pen": 4000.0, "hammer": 12000.0, "relocate": 4500.0}.items():
        cfg = paper(task)
        assert cfg.eval.target_return == target
        assert (cfg.train.steps, cfg.eval.every) == (50_000, 5_000)


def test_only_the_product_variants_scale_g_t():
    assert paper("hopper-medium", "dt_prod").train.rtg_scale == 3600.0
    for variant in ("dt", "dt_rot", "condt_wo_prod"):
        assert paper("hopper-medium", variant).train.rtg_scale == 1000.0  # DT's own scale
        assert paper("qbert", variant).train.rtg_scale == 1.0


def test_the_reference_preset_takes_the_codes_values():
    # docs/fidelity.md items 5, 10, 11, 12, 13
    assert reference("pen").eval.target_return == 10000.0
    assert reference("hopper-medium").train.rtg_scale == 1000.0
    assert reference("qbert").train.rtg_scale == 15000.0
    cfg = resolve(RunConfig(dataset="hopper-medium", fidelity="reference", model={"embed_dim": 64}))
    assert cfg.model.compress_dim == 64  # tied to h
    assert reference("hopper-medium").model.embedding == "mlp"
    assert reference("hopper-medium", "dt").model.embedding == "linear"
    pong = reference("pong", num_transitions=500_000)
    assert pong.train.steps == 5 * (500_000 // 512) and pong.contrastive.batch_size == 32


# -- the rules -----------------------------------------------------------------------------------

def _trials():
    for fidelity, variant, name in itertools.product(FIDELITIES, VARIANTS, DATASETS):
        spec = get_spec(name)
        yield Trial(fidelity, spec.domain, spec.env_name, spec.quality, variant, 128, None,
                    spec.max_ep_len)


def test_every_trial_gets_every_preset_field_from_exactly_one_row():
    fields = {field for row in PRESETS.values() for field in row}
    for trial in _trials():
        assert set(defaults(trial)) == fields, trial  # defaults() raises on a field set twice


# A user value for every field the presets fill, each different from every preset value.
USER_VALUES = {
    "model.n_layer": 2, "model.n_head": 2, "model.context_length": 7, "model.activation": "gelu",
    "model.max_ep_len": 321, "model.compress_dim": 33, "model.embedding": "mlp",
    "model.rotation": "shifted_gaussian", "model.rotation_keeps_return_token": True,
    "model.layout": "mingpt",
    "train.steps": 77, "train.pretrain_warmup_steps": 17, "train.batch_size": 9, "train.lr": 3e-5,
    "train.weight_decay": 0.05,
    "train.betas": (0.8, 0.9), "train.warmup_steps": 11, "train.lr_decay": "cosine",
    "train.grad_clip": 0.5, "train.pretrain_steps": 13, "train.pretrain_lr": 1e-3,
    "train.embedding_lr_scale": 0.5, "train.lr_schedule": "reference", "train.beta": 0.3,
    "train.beta_after_pretrain": 0.2, "train.rtg_scale": 7.0, "train.trajectory_sampling": "return",
    "train.min_trajectory_length": 2, "train.state_norm_eps": 1e-3,
    "contrastive.batch_size": 6, "contrastive.classes": "trajectory_window",
    "contrastive.loss": "rcrl", "contrastive.bucket_range": "target",
    "contrastive.samples_per_class": 4, "contrastive.window": 8, "contrastive.include_padding": True,
    "eval.episodes": 3, "eval.every": 5, "eval.target_return": 123.0, "eval.deterministic": False,
}


def test_user_values_cover_every_preset_field():
    assert set(USER_VALUES) == {field for row in PRESETS.values() for field in row}


@pytest.mark.parametrize("fidelity", FIDELITIES)
@pytest.mark.parametrize("dataset", ["hopper-medium", "pong", "pen"])
def test_user_values_are_never_overwritten(fidelity, dataset):
    cfg = RunConfig(dataset=dataset, variant="condt", fidelity=fidelity).with_overrides(USER_VALUES)
    got = resolve(cfg, num_transitions=12345, max_ep_len=999).flat()
    for key, value in USER_VALUES.items():
        assert got[key] == (list(value) if isinstance(value, tuple) else value), key
    # and a single override leaves the other fields to the presets
    one = resolve(RunConfig(dataset=dataset, fidelity=fidelity).with_overrides({"train.lr": 3e-5}))
    base = resolve(RunConfig(dataset=dataset, fidelity=fidelity))
    assert one.train.lr == 3e-5
    assert {k: v for k, v in one.flat().items() if k != "train.lr"} == \
        {k: v for k, v in base.flat().items() if k != "train.lr"}


def test_the_baselines_have_no_contrastive_phase_whatever_the_user_set():
    cfg = RunConfig(dataset="hopper-medium", variant="dt").with_overrides(
        {"train.pretrain_steps": 7, "train.beta": 0.5, "train.beta_after_pretrain": 0.5})
    t = resolve(cfg).train
    assert (t.pretrain_steps, t.beta, t.beta_after_pretrain) == (0, 0.0, 0.0)
    # a ConDT variant keeps them
    t = resolve(cfg.with_overrides({"variant": "condt"})).train
    assert (t.pretrain_steps, t.beta, t.beta_after_pretrain) == (7, 0.5, 0.5)
