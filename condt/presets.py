"""The paper's hyperparameters as data (Tables 4-6), eval targets, and the two fidelity presets.

`resolve(config)` fills every field left ``None`` from (fidelity, domain, dataset, variant);
values a user set are never overwritten. Sources: paper Tables 4, 5, 6 and App. 3; reference code
behaviour from the spec (§2-§9). Decisions where they differ: docs/fidelity.md.
"""

from __future__ import annotations

from typing import Any

from condt.config import RunConfig, is_contrastive, uses_product, uses_rotation
from condt.data.catalog import get_spec

# Table 4 (unchanged from the original DT paper)
GPT_CONFIG = {
    "gym": {"n_layer": 3, "n_head": 1, "context_length": 20, "activation": "relu"},
    "atari": {"n_layer": 6, "n_head": 8, "context_length": 30, "activation": "gelu"},
    "adroit": {"n_layer": 3, "n_head": 1, "context_length": 5, "activation": "relu"},
}

# Target returns g_1 at evaluation. Paper: §5.1 (gym), Table 2 (Atari), Table 3 (Adroit).
PAPER_TARGETS = {
    "hopper": 3600.0, "halfcheetah": 12000.0, "walker2d": 5000.0,
    "breakout": 90.0, "qbert": 14000.0, "pong": 20.0, "seaquest": 1150.0,
    "pen": 4000.0, "hammer": 12000.0, "relocate": 4500.0,
}
# The reference code's Adroit targets differ (spec §9.1, §13.12); the others match.
REFERENCE_TARGETS = {**PAPER_TARGETS, "pen": 10000.0, "hammer": 17000.0, "relocate": 6000.0}

# Table 6 (gym, per dataset): pre-train?, |s_a|, beta in parallel mode.
GYM_TABLE6 = {
    ("hopper", "medium"): (True, 50, None),
    ("halfcheetah", "medium"): (False, 50, 0.01),
    ("walker2d", "medium"): (True, 50, None),
    **{(env, q): (True, 128, None)
       for env in ("hopper", "halfcheetah", "walker2d") for q in ("medium-replay", "medium-expert")},
}
# Table 5 (Atari, per game): pre-train?, scaled g_t?, |s_a|, B, B_C, beta.
ATARI_TABLE5 = {
    "breakout": (True, False, 64, 128, 32, None),
    "qbert": (False, True, 64, 128, 32, 0.1),
    "pong": (True, False, 256, 512, 64, None),
    "seaquest": (False, True, 64, 128, 32, 0.1),
}
# Reference code's Atari rtg divisors for the Product models with --scaled (spec §5.3).
REFERENCE_ATARI_SCALE = {"breakout": 100.0, "seaquest": 1500.0, "qbert": 15000.0, "pong": 50.0}
# DT's own g scale for gym/Adroit (original DT, kept for the non-Product variants).
DT_GYM_SCALE = 1000.0

ATARI_EPOCHS = {"paper": 10, "reference": 5}  # spec §13.13


def _domain_defaults(cfg: RunConfig, domain: str, env: str, quality: str,
                     num_transitions: int | None) -> dict[str, Any]:
    """Nested dict of defaults for this trial; only None fields of `cfg` take them."""
    paper = cfg.fidelity == "paper"
    variant = cfg.variant
    contrastive = is_contrastive(variant)
    d: dict[str, dict[str, Any]] = {"model": dict(GPT_CONFIG[domain]), "train": {}, "contrastive": {},
                                    "eval": {}}
    m, t, c, e = d["model"], d["train"], d["contrastive"], d["eval"]
    # the Atari DT is the original DT's minGPT in both presets (docs/fidelity.md item 32)
    m["layout"] = "mingpt" if domain == "atari" else "dt"
    e["target_return"] = (PAPER_TARGETS if paper else REFERENCE_TARGETS)[env]
    # Evaluation protocol. gym/Adroit: deterministic actions; the code runs 3 env seeds x 100
    # episodes (spec §9.1), the paper does not say - we default to 100 episodes. Atari: actions
    # sampled from the softmax, 10 episodes (spec §9.2; the original DT's protocol).
    e["deterministic"] = domain != "atari"
    e["episodes"] = 10 if domain == "atari" else (100 if paper else 300)

    if domain in ("gym", "adroit"):
        if domain == "gym":
            pretrain, s_a, beta = GYM_TABLE6[(env, quality)]
            steps_per_epoch = 10_000
        else:  # no Adroit hyperparameter table in the paper: reference defaults, parallel, beta 0.1
            pretrain, s_a, beta = False, 128, 0.1
            steps_per_epoch = 5_000
        t.update(steps=10 * steps_per_epoch, batch_size=64, lr=1e-4, weight_decay=1e-4,
                 betas=(0.9, 0.999), warmup_steps=10_000, lr_decay="none", grad_clip=0.25,
                 pretrain_lr=6e-3, trajectory_sampling="length")
        c.update(batch_size=64)
        e.update(every=steps_per_epoch)
        target = e["target_return"]
        if paper:
            # "we scale g_t by the maximum target returns" - said of DT+Prod and ConDT (App. 3)
            t["rtg_scale"] = target if uses_product(variant) else DT_GYM_SCALE
            m["compress_dim"] = s_a
        else:
            t["rtg_scale"] = DT_GYM_SCALE  # always /1000 in the code (spec §5.3)
            m["compress_dim"] = cfg.model.embed_dim  # hard-coded 128, tied to h (spec §2.5)
        pretrain_steps = 100_000 if (contrastive and pretrain) else 0  # spec §8.1 (paper silent)
        parallel_beta = beta if beta is not None else 0.1
    else:  # atari
        pretrain, scaled, s_a, batch, batch_c, beta = ATARI_TABLE5[env]
        n = num_transitions or 500_000
        steps_per_epoch = max(1, n // batch)  # "size of the training set / batch size"
        epochs = ATARI_EPOCHS[cfg.fidelity]
        t.update(steps=epochs * steps_per_epoch, batch_size=batch, lr=6e-4, weight_decay=0.1,
                 betas=(0.9, 0.95), warmup_steps=3, lr_decay="cosine", grad_clip=1.0,
                 pretrain_lr=6e-4, trajectory_sampling="length")
        e.update(every=steps_per_epoch)
        m["compress_dim"] = s_a
        if paper:
            t["rtg_scale"] = e["target_return"] if (scaled and uses_product(variant)) else 1.0
        else:
            t["rtg_scale"] = (REFERENCE_ATARI_SCALE[env]
                              if (scaled and uses_product(variant)) else 1.0)
        pretrain_steps = 2_000 if (contrastive and pretrain) else 0
        parallel_beta = beta if beta is not None else 0.1
        c["batch_size"] = batch_c if (paper or not pretrain_steps) else 32  # §4.3: 32 in pre-training

    t["pretrain_steps"] = pretrain_steps
    # beta weighs L_SimRCRL in parallel mode (Eq. 5); after pre-training see beta_after_pretrain
    t["beta"] = parallel_beta if contrastive else 0.0
    if paper:
        t.update(lr_schedule="paper", embedding_lr_scale=0.1, min_trajectory_length=1,
                 beta_after_pretrain=0.0, state_norm_eps=1e-6)
        m.update(embedding="linear", rotation="haar", rotation_keeps_return_token=False)
        c.update(classes="return_bucket", loss="sim_rcrl", bucket_range="data", samples_per_class=2,
                 window=m["context_length"], include_padding=False)
    else:
        # gym: beta still applies after pre-training (spec §8.1, §13.9); Atari turns it off.
        # Atari's reference pre-training runs at a constant lr with one group (spec §8.2): the
        # LambdaLR quirk is gym/Adroit's only.
        t.update(lr_schedule="reference" if domain != "atari" else "paper", embedding_lr_scale=1.0,
                 min_trajectory_length=4 if domain != "atari" else 1,
                 beta_after_pretrain=(t["beta"] if domain != "atari" else 0.0),
                 state_norm_eps=1.1e-5 if domain != "atari" else 1e-6)
        if domain != "atari":
            t["pretrain_lr"] = 0.00603217  # the code's hard-coded tuned value (spec §8.1)
        # MLP embeddings only where the code has them: the two ConDT variants (spec §2.5, §13.5)
        m.update(embedding="mlp" if (domain != "atari" and contrastive) else "linear",
                 rotation="shifted_gaussian",
                 rotation_keeps_return_token=(domain == "atari"))
        c.update(classes="trajectory_window", loss="ntxent", bucket_range="target",
                 window=(15 if domain == "atari" else m["context_length"]),
                 samples_per_class=(3 if domain != "atari" or env == "pong" else 2),
                 include_padding=(domain != "atari"))
    if not uses_rotation(variant):
        m["rotation_keeps_return_token"] = False
    return d


def resolve(cfg: RunConfig, num_transitions: int | None = None, max_ep_len: int | None = None) -> RunConfig:
    """Return a copy of `cfg` with every ``None`` field filled from the presets."""
    spec = get_spec(cfg.dataset)
    defaults = _domain_defaults(cfg, spec.domain, spec.env_name, spec.quality, num_transitions)
    defaults["model"]["max_ep_len"] = max_ep_len or spec.max_ep_len
    data = cfg.model_dump()
    for section, values in defaults.items():
        for key, value in values.items():
            if data[section].get(key) is None:
                data[section][key] = value
    if not is_contrastive(cfg.variant):
        # no contrastive objective: nothing to pre-train or weigh. A sweep-wide override such as
        # train.pretrain_steps=1000 applies to the ConDT variants and is void for the baselines.
        data["train"].update(pretrain_steps=0, beta=0.0, beta_after_pretrain=0.0)
    return RunConfig.model_validate(data)


def preset_summary(dataset: str, variant: str, fidelity: str = "paper") -> dict[str, Any]:
    """The resolved config as a flat dict (for `condt presets` and the dashboard form)."""
    return resolve(RunConfig(dataset=dataset, variant=variant, fidelity=fidelity)).flat()
