"""The paper's hyperparameters as data (Tables 4-6), eval targets, and the two fidelity presets.

`resolve(config)` fills every field left ``None`` from (fidelity, domain, dataset, variant);
values a user set are never overwritten. Sources: paper Tables 4, 5, 6 and App. 3, and what the
authors' code does. Where the two differ, docs/fidelity.md records the decision (items 1-41).

How to read the presets. `PRESETS` holds rows keyed by (fidelity, domain, variant); in a key,
``"*"`` matches anything and a tuple matches its members. A trial takes each field from the one
row that matches it and names the field: no two matching rows name the same field, so there is
no precedence to work out (`defaults` raises if a row would break that). A value is a constant,
or a small named function of the `Trial` where it depends on the dataset: its row of Table 5/6
(`hyper`), its target return, its size (`steps_per_epoch`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

from condt.config import VARIANTS, RunConfig, is_contrastive, uses_product
from condt.data.catalog import UnknownDatasetName, get_spec
from condt.data.registry import DatasetFacts
from condt.data.trajectories import OfflineDataset

# -- the paper's tables ------------------------------------------------------------------------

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
# The authors' code has other Adroit targets (docs/fidelity.md item 12); the others match.
REFERENCE_TARGETS = {**PAPER_TARGETS, "pen": 10000.0, "hammer": 17000.0, "relocate": 6000.0}


class Hyper(NamedTuple):
    """One row of Table 5 (Atari) or Table 6 (gym), in the tables' column order.

    The columns that are the same in every row of a table (Pre-Train lr, Main lr, tau) are in
    the domain rows of `PRESETS`, or the config's defaults (tau)."""

    pretrain: bool  # Pre-Train: ✓ the ConDT variants pre-train their embeddings, ✗ parallel
    scaled: bool  # Scaled g_t: DT+Prod and ConDT divide g_t by the target return
    s_a: int  # |s_a|, the DTSA output size
    batch_size: int  # B
    contrastive_batch_size: int  # B_C
    beta: float | None  # β in parallel training; None where the table has ✗


# Table 6 (gym, per dataset)
GYM_TABLE6: dict[tuple[str, str], Hyper] = {
    ("hopper", "medium"): Hyper(True, True, 50, 64, 64, None),
    ("halfcheetah", "medium"): Hyper(False, True, 50, 64, 64, 0.01),
    ("walker2d", "medium"): Hyper(True, True, 50, 64, 64, None),
    ("hopper", "medium-replay"): Hyper(True, True, 128, 64, 64, None),
    ("halfcheetah", "medium-replay"): Hyper(True, True, 128, 64, 64, None),
    ("walker2d", "medium-replay"): Hyper(True, True, 128, 64, 64, None),
    ("hopper", "medium-expert"): Hyper(True, True, 128, 64, 64, None),
    ("halfcheetah", "medium-expert"): Hyper(True, True, 128, 64, 64, None),
    ("walker2d", "medium-expert"): Hyper(True, True, 128, 64, 64, None),
}
# Table 5 (Atari, per game)
ATARI_TABLE5: dict[str, Hyper] = {
    "breakout": Hyper(True, False, 64, 128, 32, None),
    "qbert": Hyper(False, True, 64, 128, 32, 0.1),
    "pong": Hyper(True, False, 256, 512, 64, None),
    "seaquest": Hyper(False, True, 64, 128, 32, 0.1),
}
# The paper has no Adroit hyperparameter table: the code's gym defaults, parallel training with
# beta 0.1, |s_a| 128, g_t scaled like gym (docs/fidelity.md item 30).
ADROIT_HYPER = Hyper(False, True, 128, 64, 64, 0.1)

# App. 3: "10 epochs with 10k and 5k iterations per epoch" (gym, Adroit); Atari: the size of the
# training set / B, with DQN-replay's 1 % (500k transitions) when the size is not known.
STEPS_PER_EPOCH = {"gym": 10_000, "adroit": 5_000}
ATARI_TRANSITIONS = 500_000
ATARI_EPOCHS = {"paper": 10, "reference": 5}  # the code's default is 5 (docs/fidelity.md item 13)

# g_t divisors where g_t is not scaled by the target: the original DT's (gym/Adroit 1000, Atari 1)
DT_GYM_SCALE = 1000.0
DT_RTG_SCALE = {"gym": DT_GYM_SCALE, "adroit": DT_GYM_SCALE, "atari": 1.0}
# The code's Atari divisors for the Product models with --scaled (docs/fidelity.md item 10).
REFERENCE_ATARI_SCALE = {"breakout": 100.0, "seaquest": 1500.0, "qbert": 15000.0, "pong": 50.0}
# The code's Atari contrastive classes: 15-step windows, 2 samples each, 3 for Pong (item 1)
REFERENCE_ATARI_WINDOW = 15
REFERENCE_ATARI_SAMPLES_PER_CLASS = {"breakout": 2, "qbert": 2, "pong": 3, "seaquest": 2}
# The code's Atari pre-training always draws 32 windows, Pong included (item 13)
REFERENCE_ATARI_PRETRAIN_BATCH = 32


# -- the trial a preset is looked up for -------------------------------------------------------

@dataclass(frozen=True)
class Trial:
    """What the presets depend on: the key, the dataset, and the few config values that feed
    computed defaults."""

    fidelity: str
    domain: str
    env: str
    quality: str
    variant: str
    embed_dim: int  # the config's h, user-set or default
    num_transitions: int | None  # size of the loaded dataset, when known
    max_ep_len: int  # rows of the timestep table

    @property
    def hyper(self) -> Hyper:
        """The dataset's row of Table 6 (gym) or Table 5 (Atari); Adroit has no table."""
        if self.domain == "gym":
            return GYM_TABLE6[(self.env, self.quality)]
        if self.domain == "atari":
            return ATARI_TABLE5[self.env]
        return ADROIT_HYPER

    @property
    def target_return(self) -> float:
        return (PAPER_TARGETS if self.fidelity == "paper" else REFERENCE_TARGETS)[self.env]

    @property
    def pretrains(self) -> bool:
        """A ConDT variant on a dataset whose table row ticks Pre-Train."""
        return is_contrastive(self.variant) and self.hyper.pretrain


Value = Any  # a constant, or a function Trial -> value


# -- computed values ---------------------------------------------------------------------------

def table4(column: str) -> Callable[[Trial], Any]:
    """The domain's column of Table 4."""
    return lambda t: GPT_CONFIG[t.domain][column]


def hyper(column: str) -> Callable[[Trial], Any]:
    """The dataset's cell of Table 5/6 (`Hyper` field name)."""
    return lambda t: getattr(t.hyper, column)


def per_env(table: dict[str, Any]) -> Callable[[Trial], Any]:
    """The value of a per-environment (per-game) table."""
    return lambda t: table[t.env]


def steps_per_epoch(t: Trial) -> int:
    """gym 10k, Adroit 5k; Atari "the size of the training set / batch size" (App. 3)."""
    if t.domain == "atari":
        return max(1, (t.num_transitions or ATARI_TRANSITIONS) // t.hyper.batch_size)
    return STEPS_PER_EPOCH[t.domain]


def epochs(n: int) -> Callable[[Trial], int]:
    """Main-phase steps of n epochs."""
    return lambda t: n * steps_per_epoch(t)


def pretrain_steps_if_ticked(steps: int) -> Callable[[Trial], int]:
    """`steps` where the table ticks Pre-Train, else 0 (parallel training). The step counts are
    the code's hard-coded ones (gym 100k, Atari 2k); the paper does not give them."""
    return lambda t: steps if t.pretrains else 0


def parallel_beta(t: Trial) -> float:
    """β of Eq. 5: the table's value, 0.1 (the code's default) where the table has ✗."""
    beta = t.hyper.beta
    return beta if beta is not None else 0.1


def hidden_size(t: Trial) -> int:
    """The config's h: the code hard-codes |s_a| = 128 and ties it to h (docs/fidelity.md item 11)."""
    return t.embed_dim


def episode_horizon(t: Trial) -> int:
    return t.max_ep_len


def paper_rtg_scale(t: Trial) -> float:
    """App. 3: "we scale g_t by the maximum target returns", said of DT+Prod and ConDT, where
    Table 5/6 ticks Scaled g_t; otherwise DT's divisor (item 10)."""
    if t.hyper.scaled and uses_product(t.variant):
        return t.target_return
    return DT_RTG_SCALE[t.domain]


def reference_rtg_scale(t: Trial) -> float:
    """The code: gym/Adroit always /1000; Atari divides only the Product models with --scaled,
    by a per-game constant (docs/fidelity.md item 10)."""
    if t.domain == "atari" and t.hyper.scaled and uses_product(t.variant):
        return REFERENCE_ATARI_SCALE[t.env]
    return DT_RTG_SCALE[t.domain]


def reference_atari_contrastive_batch(t: Trial) -> int:
    """The code's pre-training draws 32 windows whatever B_C is; parallel training uses B_C."""
    return REFERENCE_ATARI_PRETRAIN_BATCH if t.pretrains else t.hyper.contrastive_batch_size


# -- the presets -------------------------------------------------------------------------------

ANY = "*"
GYM_ADROIT = ("gym", "adroit")
CONTRASTIVE = ("condt_wo_prod", "condt")
BASELINES = ("dt", "dt_rot", "dt_prod")
NOT_ROTATION = tuple(v for v in VARIANTS if v != "dt_rot")

PRESETS: dict[tuple[Any, Any, Any], dict[str, Value]] = {
    # ---- both presets -------------------------------------------------------------------------
    (ANY, ANY, ANY): {
        "model.n_layer": table4("n_layer"),
        "model.n_head": table4("n_head"),
        "model.context_length": table4("context_length"),
        "model.activation": table4("activation"),
        "model.max_ep_len": episode_horizon,
        "train.batch_size": hyper("batch_size"),
        # "length": what the original DT and the paper's runs do (docs/fidelity.md item 14)
        "train.trajectory_sampling": "length",
        "eval.every": steps_per_epoch,
    },
    (ANY, GYM_ADROIT, ANY): {
        "model.layout": "dt",
        "train.steps": epochs(10),
        "train.lr": 1e-4, "train.weight_decay": 1e-4, "train.betas": (0.9, 0.999),
        "train.warmup_steps": 10_000, "train.lr_decay": "none", "train.grad_clip": 0.25,
        # the code's LambdaLR warmup, which its pre-training lr is divided by whatever the budget
        # (~6e-7, item 8); only lr_schedule="reference" reads it
        "train.pretrain_warmup_steps": 10_000,
        "eval.deterministic": True,  # greedy actions
    },
    (ANY, "atari", ANY): {
        "model.layout": "mingpt",  # the original DT's minGPT (docs/fidelity.md item 32)
        "train.lr": 6e-4, "train.weight_decay": 0.1, "train.betas": (0.9, 0.95),
        "train.warmup_steps": 3, "train.lr_decay": "cosine", "train.grad_clip": 1.0,
        "train.pretrain_warmup_steps": 3,  # unread: Atari's schedule is the paper's in both presets
        "train.pretrain_lr": 6e-4,
        # actions sampled from the softmax over 10 episodes: the original DT's protocol
        "eval.deterministic": False, "eval.episodes": 10,
    },
    (ANY, GYM_ADROIT, CONTRASTIVE): {"train.pretrain_steps": pretrain_steps_if_ticked(100_000)},
    (ANY, "atari", CONTRASTIVE): {"train.pretrain_steps": pretrain_steps_if_ticked(2_000)},
    # beta weighs L_SimRCRL in parallel mode (Eq. 5); after pre-training: beta_after_pretrain
    (ANY, ANY, CONTRASTIVE): {"train.beta": parallel_beta},
    (ANY, ANY, BASELINES): {"train.pretrain_steps": 0, "train.beta": 0.0},

    # ---- fidelity="paper" ---------------------------------------------------------------------
    ("paper", ANY, ANY): {
        "model.compress_dim": hyper("s_a"),
        "model.embedding": "linear",  # Alg. 1 (item 5)
        "model.rotation": "haar",  # item 7
        "model.rotation_keeps_return_token": False,  # Eq. 3 (item 6)
        "train.lr_schedule": "paper",
        "train.embedding_lr_scale": 0.1,  # "slowed learning rate" (items 8, 28)
        "train.min_trajectory_length": 1,
        "train.beta_after_pretrain": 0.0,  # Tables 5/6: β ✗ with pre-training (item 9)
        "train.state_norm_eps": 1e-6,
        "train.rtg_scale": paper_rtg_scale,
        "contrastive.batch_size": hyper("contrastive_batch_size"),
        "contrastive.classes": "return_bucket",  # Alg. 2 (item 1)
        "contrastive.loss": "sim_rcrl",  # Eq. 4 (item 2)
        "contrastive.bucket_range": "data",  # paper §3 (item 29)
        "contrastive.samples_per_class": 2,
        "contrastive.window": table4("context_length"),
        "contrastive.include_padding": False,
        "eval.target_return": per_env(PAPER_TARGETS),
    },
    ("paper", GYM_ADROIT, ANY): {
        "train.pretrain_lr": 6e-3,  # Table 6
        # the paper does not give the episode count; the code runs 3 env seeds x 100 episodes
        "eval.episodes": 100,
    },
    ("paper", "atari", ANY): {"train.steps": epochs(ATARI_EPOCHS["paper"])},

    # ---- fidelity="reference": what the authors' code does ---------------------------------------
    ("reference", ANY, ANY): {
        "model.rotation": "shifted_gaussian",  # item 7
        "train.embedding_lr_scale": 1.0,  # item 8
        "train.rtg_scale": reference_rtg_scale,
        "contrastive.classes": "trajectory_window",  # item 1
        "contrastive.loss": "ntxent",  # item 2
        "contrastive.bucket_range": "target",  # item 29
        "eval.target_return": per_env(REFERENCE_TARGETS),
    },
    ("reference", GYM_ADROIT, ANY): {
        "model.compress_dim": hidden_size,  # item 11
        "model.rotation_keeps_return_token": False,
        "train.lr_schedule": "reference",  # the code's LambdaLR quirk (item 8)
        "train.pretrain_lr": 0.00603217,  # the code's hard-coded tuned value (item 8)
        "train.min_trajectory_length": 4,  # drops trajectories of <= 3 steps (item 17)
        "train.state_norm_eps": 1.1e-5,  # item 25
        "contrastive.batch_size": hyper("contrastive_batch_size"),
        "contrastive.window": table4("context_length"),
        "contrastive.samples_per_class": 3,
        "contrastive.include_padding": True,  # item 18
        "eval.episodes": 300,  # 3 env seeds x 100 episodes
    },
    # MLP embeddings only where the code has them: the two ConDT variants (item 5); beta still
    # applies after pre-training (item 9)
    ("reference", GYM_ADROIT, CONTRASTIVE): {
        "model.embedding": "mlp", "train.beta_after_pretrain": parallel_beta,
    },
    ("reference", GYM_ADROIT, BASELINES): {
        "model.embedding": "linear", "train.beta_after_pretrain": 0.0,
    },
    ("reference", "atari", ANY): {
        "model.compress_dim": hyper("s_a"),
        "model.embedding": "linear",
        "train.steps": epochs(ATARI_EPOCHS["reference"]),
        # pre-training at a constant lr, one lr for every group: the paper schedule with the
        # embeddings unscaled (item 8); the main phase has no contrastive term (item 9)
        "train.lr_schedule": "paper",
        "train.min_trajectory_length": 1,
        "train.beta_after_pretrain": 0.0,
        "train.state_norm_eps": 1e-6,
        "contrastive.batch_size": reference_atari_contrastive_batch,
        "contrastive.window": REFERENCE_ATARI_WINDOW,
        "contrastive.samples_per_class": per_env(REFERENCE_ATARI_SAMPLES_PER_CLASS),
        "contrastive.include_padding": False,  # its windows are never padded
    },
    ("reference", "atari", "dt_rot"): {"model.rotation_keeps_return_token": True},  # item 6
    ("reference", "atari", NOT_ROTATION): {"model.rotation_keeps_return_token": False},
}


def _matches(pattern: Any, value: str) -> bool:
    return pattern == ANY or pattern == value or (isinstance(pattern, tuple) and value in pattern)


def defaults(trial: Trial) -> dict[str, Any]:
    """Dotted field -> preset value for this trial, from the rows of `PRESETS` that match it."""
    out: dict[str, Any] = {}
    source: dict[str, tuple[Any, Any, Any]] = {}
    for key, row in PRESETS.items():
        fidelity, domain, variant = key
        if not (_matches(fidelity, trial.fidelity) and _matches(domain, trial.domain)
                and _matches(variant, trial.variant)):
            continue
        for field, value in row.items():
            if field in out:
                raise RuntimeError(f"presets: {field} is set by two rows, {source[field]} and {key}")
            out[field] = value(trial) if callable(value) else value
            source[field] = key
    return out


def resolve(cfg: RunConfig, num_transitions: int | None = None, max_ep_len: int | None = None) -> RunConfig:
    """Return a copy of `cfg` with every ``None`` field filled from the presets."""
    spec = get_spec(cfg.dataset)
    trial = Trial(fidelity=cfg.fidelity, domain=spec.domain, env=spec.env_name, quality=spec.quality,
                  variant=cfg.variant, embed_dim=cfg.model.embed_dim, num_transitions=num_transitions,
                  max_ep_len=max_ep_len or spec.max_ep_len)
    data = cfg.model_dump()
    for dotted, value in defaults(trial).items():
        section, key = dotted.split(".")
        if data[section].get(key) is None:
            data[section][key] = value
    if not is_contrastive(cfg.variant):
        # no contrastive objective: nothing to pre-train or weigh. A sweep-wide override such as
        # train.pretrain_steps=1000 applies to the ConDT variants and is void for the baselines.
        data["train"].update(pretrain_steps=0, beta=0.0, beta_after_pretrain=0.0)
    return RunConfig.model_validate(data)


@functools.lru_cache(maxsize=None)
def preset_pretrains(dataset: str, variant: str, fidelity: str = "paper") -> bool:
    """Whether the preset pre-trains this cell: the ConDT variants where Table 6 (or the code)
    ticks Pre-Train; not the baselines, nor a parallel-trained cell (gym's halfcheetah-medium:
    L_ConDT with β = 0.01 from the first step). A dataset outside the catalog: True (its
    preset is the domain's)."""
    if not is_contrastive(variant):
        return False
    try:
        cfg = resolve(RunConfig(dataset=dataset, variant=variant, fidelity=fidelity))
    except UnknownDatasetName:
        return True
    return bool(cfg.train.pretrain_steps)


def preset_summary(dataset: str, variant: str, fidelity: str = "paper") -> dict[str, Any]:
    """The resolved config as a flat dict (for `condt presets` and the dashboard form)."""
    return resolve(RunConfig(dataset=dataset, variant=variant, fidelity=fidelity)).flat()


def resolve_config(config: RunConfig, facts: DatasetFacts | OfflineDataset) -> RunConfig:
    """`config` with every preset field filled for this dataset (user-set values stay): the one
    caller of `resolve`, where the presets meet the dataset."""
    if isinstance(facts, OfflineDataset):
        facts = DatasetFacts.of(facts)
    spec = get_spec(config.dataset)
    # Atari: one timestep row per step the data has, so evaluation past the longest episode reuses
    # its last trained row (docs/fidelity.md item 33); gym/Adroit: at least the env's horizon
    rows = facts.max_episode_length
    max_ep_len = rows if spec.domain == "atari" else max(spec.max_ep_len, rows)
    return resolve(config, num_transitions=facts.num_transitions, max_ep_len=max_ep_len)
