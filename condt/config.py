"""One `RunConfig` describes a trial completely.

The same object is the CLI's `--config` file, the `--set` overrides, the REST payload's `config`
and the MLflow params (flattened with dots). Unknown keys are errors everywhere.

Fields whose paper and reference-code behaviour differ default to ``None`` where the right value
depends on the fidelity preset or the dataset; `condt.presets.resolve` fills them in.
`docs/fidelity.md` is the decision table.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

VARIANTS: tuple[str, ...] = ("dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt")
VARIANT_LABELS: dict[str, str] = {
    "dt": "DT",
    "dt_rot": "DT+Rot",
    "dt_prod": "DT+Prod",
    "condt_wo_prod": "ConDT w/o Prod",
    "condt": "ConDT",
}
FIDELITIES: tuple[str, ...] = ("paper", "reference")

Variant = Literal["dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt"]
Fidelity = Literal["paper", "reference"]


def uses_product(variant: str) -> bool:
    """DT+Prod and ConDT: z_g multiplies the state and action embeddings (Alg. 1 EMBEDDINGS)."""
    return variant in ("dt_prod", "condt")


def uses_rotation(variant: str) -> bool:
    return variant == "dt_rot"


def is_contrastive(variant: str) -> bool:
    """ConDT w/o Prod and ConDT add DTSA (the compression layer) and L_SimRCRL."""
    return variant in ("condt_wo_prod", "condt")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ModelConfig(_Strict):
    embed_dim: int = Field(128, ge=8, description="hidden size h (Table 4: 128)")
    n_layer: int | None = Field(None, ge=1, description="transformer layers (Table 4: gym 3, Atari 6)")
    n_head: int | None = Field(None, ge=1, description="attention heads (Table 4: gym 1, Atari 8)")
    context_length: int | None = Field(None, ge=1, description="K (Table 4: gym 20, Atari 30, Adroit 5)")
    dropout: float = Field(0.1, ge=0.0, lt=1.0)
    activation: Literal["relu", "gelu"] | None = Field(
        None, description="MLP activation in the blocks: gym relu (DT code default), Atari gelu"
    )
    compress_dim: int | None = Field(
        None, ge=2, description="|s_a|, the DTSA output size (Table 6: 50 for M, 128 otherwise)"
    )
    embedding: Literal["linear", "mlp"] | None = Field(
        None,
        description="state/action embeddings of the contrastive variants: paper Alg. 1 'linear'; "
        "reference code: 2-layer LeakyReLU MLPs (docs/fidelity.md item 5)",
    )
    rotation: Literal["haar", "shifted_gaussian"] | None = Field(
        None, description="DT+Rot matrices: true Haar (paper) or the code's shifted Gaussian "
        "(docs/fidelity.md item 7)"
    )
    rotation_keeps_return_token: bool | None = Field(
        None, description="Atari reference DT+Rot keeps the return token (3 tokens; docs/fidelity.md item 6)"
    )
    layout: Literal["dt", "mingpt"] | None = Field(
        None, description="positions and head: 'dt' = a learned vector per timestep on every token, "
        "LayerNorm on the tokens, a biased head (the gym DT); 'mingpt' = the Atari DT of the "
        "reference code: a learned vector per token position plus one per window-start timestep, "
        "both zero-initialised, no input LayerNorm, a head without bias (docs/fidelity.md item 32)"
    )
    max_ep_len: int | None = Field(
        None, ge=1, description="rows of the timestep table: Atari the dataset's longest episode "
        "(steps past it clamp to its last row), gym/Adroit at least the env's horizon")


class TrainConfig(_Strict):
    steps: int | None = Field(None, ge=0, description="main-phase gradient steps")
    batch_size: int | None = Field(None, ge=1, description="B (Tables 5-6)")
    lr: float | None = Field(None, gt=0, description="Main lr (Tables 5-6)")
    weight_decay: float | None = Field(None, ge=0)
    betas: tuple[float, float] | None = None
    warmup_steps: int | None = Field(None, ge=0)
    lr_decay: Literal["none", "cosine"] | None = Field(None, description="after warmup")
    grad_clip: float | None = Field(None, gt=0, description="global grad-norm clip")
    pretrain_steps: int | None = Field(
        None, ge=0, description="L_SimRCRL-only steps on the embedding layers before the main phase "
        "(ConDT variants only; always 0 for DT, DT+Rot, DT+Prod)"
    )
    pretrain_lr: float | None = Field(None, gt=0, description="Pre-Train lr (Tables 5-6)")
    embedding_lr_scale: float | None = Field(
        None, gt=0, description="after pre-training, lr of the embedding layers = lr x this "
        "(paper: 'slowed learning rate on the embedding layers')",
    )
    lr_schedule: Literal["paper", "reference"] | None = Field(
        None,
        description="reference reproduces the code's LambdaLR behaviour with pre-training "
        "(pre-training at pretrain_lr/warmup, embeddings warm up to pretrain_lr; docs/fidelity.md item 8)",
    )
    pretrain_warmup_steps: int | None = Field(
        None, ge=1, description="lr_schedule='reference' only: the LambdaLR warmup whose first "
        "factor scales pre-training (pre-training runs at pretrain_lr / this). The gym/Adroit "
        "presets set the code's 10,000 whatever warmup_steps a short budget scales to (the code's "
        "pre-training lr is a constant ~6e-7, docs/fidelity.md item 8); None: warmup_steps")
    beta: float | None = Field(None, ge=0, description="weight of L_SimRCRL in parallel mode (Eq. 5)")
    beta_after_pretrain: float | None = Field(
        None, ge=0, description="beta in the main phase after pre-training (paper 0; reference code = beta)"
    )
    pretrain_freeze_return: bool = Field(
        False, description="ablation, in neither the paper nor the code: the return embedding z_g "
        "gets no update during pre-training, so L_SimRCRL can shape e_s and e_a only (the route "
        "by which a product token's state could be hidden behind its return bucket; "
        "docs/fidelity.md, the state-information probe)")
    contrastive_every: int = Field(1, ge=1, description="add the contrastive term every N steps")
    rtg_scale: float | None = Field(None, gt=0, description="g_t is divided by this (scaled g_t)")
    trajectory_sampling: Literal["length", "uniform", "return"] | None = Field(
        None, description="how DT batches pick trajectories (docs/fidelity.md item 14)"
    )
    min_trajectory_length: int | None = Field(
        None, ge=1, description="trajectories shorter than this are dropped (reference drops <= 3)"
    )
    state_norm_eps: float | None = Field(
        None, gt=0, description="sigma = std + eps for state normalisation (code: 1.1e-5 in training)")
    log_every: int = Field(100, ge=1)
    checkpoint_every: int = Field(0, ge=0, description="0: only at the end")
    precision: Literal["fp32", "bf16"] = Field(
        "fp32", description="autocast dtype for the train step (bf16: CPU or CUDA autocast; the "
        "contrastive loss stays fp32)")
    compile: bool = Field(False, description="torch.compile the model's training forward (for CUDA; "
                          "the first steps pay for the compilation)")
    threads: int | None = Field(None, ge=1, description="torch threads (None: leave as is)")

    @property
    def total_steps(self) -> int:
        """Gradient steps of the whole run: pre-training first, then the main phase."""
        if self.steps is None or self.pretrain_steps is None:
            raise ValueError("train.steps / train.pretrain_steps are unset: resolve the config first "
                             "(condt.experiment.resolve_config)")
        return self.pretrain_steps + self.steps


class ContrastiveConfig(_Strict):
    batch_size: int | None = Field(None, ge=2, description="B_C (Tables 5-6)")
    temperature: float = Field(0.1, gt=0, description="tau")
    num_buckets: int = Field(128, ge=2, description="L return buckets")
    bucket_scheme: Literal["equal_width", "quantile"] = "equal_width"
    bucket_range: Literal["data", "target"] | None = Field(
        None, description="bucket edges over the data's rtg range (paper) or [0, target] (code's DT+Rot)"
    )
    classes: Literal["return_bucket", "trajectory_window"] | None = Field(
        None, description="what makes a positive pair: same return bucket (Alg. 2) or same window (code)"
    )
    loss: Literal["sim_rcrl", "ntxent", "rcrl"] | None = Field(
        None, description="sim_rcrl (Eq. 4), ntxent (reference code), rcrl (Eq. 2, discriminator)"
    )
    similarity: Literal["cosine", "dot"] = Field("cosine", description="s(.,.) in Eq. 4")
    reduction: Literal["mean", "sum"] = Field("mean", description="Eq. 4 as written sums over anchors")
    window: int | None = Field(None, ge=1, description="trajectory_window classes: window length")
    samples_per_class: int | None = Field(None, ge=2, description="tuples drawn per class")
    include_padding: bool | None = Field(
        None, description="reference quirk: left-padded rows of short windows can be drawn "
        "(docs/fidelity.md item 18)"
    )


class EvalConfig(_Strict):
    episodes: int | None = Field(None, ge=0, description="episodes per evaluation (0: no evaluation)")
    every: int | None = Field(None, ge=0, description="evaluate every N main steps (0/None: at the end)")
    target_return: float | None = Field(None, description="g_1 at evaluation (paper: per environment)")
    seed: int = Field(0, description="environment seeds are seed*10_000 + episode index")
    batched: bool = True
    lanes: Annotated[int, Field(ge=1)] | Literal["auto"] = Field(
        "auto", description="processes a batched CPU evaluation's episodes are split over, each "
        "on its share of torch's threads (forked, Linux only; the same returns whatever the "
        "number): 'auto' takes as many as torch has threads while each gets 32 episodes (a "
        "service trial, in a Ray worker, takes 1); N: N, at most one per episode; 1: the "
        "evaluation runs in the trial's own process (condt.eval_lanes)")
    deterministic: bool | None = Field(None, description="greedy actions (gym) or sampled (Atari)")
    max_steps: int | None = Field(None, ge=1, description="cap on episode length (None: env default)")
    similarity_every: int = Field(
        0, ge=0, description="similarity probe every N steps (0: every train.log_every)")
    similarity_probe_size: int = Field(32, ge=2, description="probe samples per bucket")
    similarity_probe_buckets: int = Field(10, ge=2)
    export_embeddings: bool = True
    state_probe_size: int = Field(
        2000, ge=0, description="dataset steps of the state-information probe (probe/*), 3:1 "
        "fit/held-out, measured at initialisation, after pre-training and at every evaluation; "
        "image states use at most 1000; 0 turns it off (docs/fidelity.md, the probes)")


class RunConfig(_Strict):
    variant: Variant = "condt"
    dataset: str = "hopper-medium"
    seed: int = Field(0, ge=0)
    fidelity: Fidelity = "paper"
    device: str = Field("cpu", description="torch device: 'cpu', 'cuda', 'cuda:N', or 'auto' (CUDA "
                        "where the trial holds a GPU that torch sees, else CPU; resolved when "
                        "training starts and recorded with its reason, `condt.devices`)")
    model: ModelConfig = Field(default_factory=ModelConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    contrastive: ContrastiveConfig = Field(default_factory=ContrastiveConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)

    @field_validator("device")
    @classmethod
    def _known_device(cls, v: str) -> str:
        v = v.strip()
        if v != "auto":
            import torch

            try:
                torch.device(v)
            except (RuntimeError, ValueError):
                raise ValueError(f"device {v!r} is not a torch device: use 'cpu', 'cuda', 'cuda:0' "
                                 "or 'auto'") from None
        return v

    @field_validator("dataset")
    @classmethod
    def _dataset_not_empty(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("dataset must be a registry name such as 'hopper-medium'")
        return v.strip()

    def evaluation_steps(self) -> list[int]:
        """The main-phase steps after which the run evaluates: every `eval.every` and at the end
        (none without episodes). The trainer's schedule, for curves and cost estimates."""
        steps, every = self.train.steps or 0, self.eval.every or 0
        if not self.eval.episodes or steps <= 0:
            return []
        out = list(range(every, steps + 1, every)) if every else []
        return out if out and out[-1] == steps else [*out, steps]

    def unresolved(self) -> list[str]:
        """Dotted keys the presets still have to fill (empty once resolved)."""
        return [k for k, v in self.flat().items() if v is None and k not in OPTIONAL_FIELDS]

    # -- conversions -------------------------------------------------------------------------
    def flat(self) -> dict[str, Any]:
        """Dotted keys -> values, the MLflow params."""
        return flatten(self.model_dump(mode="json"))

    def with_overrides(self, overrides: dict[str, Any]) -> "RunConfig":
        """Apply dotted (``train.lr``) or nested overrides; unknown keys raise ValueError."""
        data = self.model_dump(mode="json")
        for key, value in overrides.items():
            _set_dotted(data, key, value)
        return RunConfig.model_validate(data)


# fields that stay None in a resolved config: None is a setting there ("leave as is", "the env's own")
OPTIONAL_FIELDS: frozenset[str] = frozenset({"train.threads", "eval.max_steps",
                                             "train.pretrain_warmup_steps"})


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


# The fields a sweep may set and stay on its preset's recipe: how long it trains, how it is
# evaluated, logged, checkpointed and placed. Any other field it sets changes what is trained
# (a model size, a learning rate, an ablation switch), and the results tables keep such runs in
# cells of their own (`recipe_overrides`, `condt.records.Budget.recipe`).
BUDGET_FIELDS: frozenset[str] = frozenset({
    "device", "seed",
    "train.steps", "train.pretrain_steps", "train.warmup_steps", "train.pretrain_warmup_steps",
    "train.log_every", "train.checkpoint_every", "train.compile", "train.threads",
    "eval.episodes", "eval.every", "eval.seed", "eval.batched", "eval.lanes",
    "eval.similarity_every", "eval.similarity_probe_size", "eval.similarity_probe_buckets",
    "eval.export_embeddings", "eval.state_probe_size",
})


def recipe_overrides(overrides: dict[str, Any] | None) -> tuple[str, ...]:
    """The fields of a sweep's `config` (nested or dotted) that leave the preset's recipe, as
    sorted ``field=value`` texts (value in JSON): empty when it sets budget fields only
    (`BUDGET_FIELDS`). What it sets counts, whatever the value: the preset's own value set by
    hand counts too, so that a later change of the preset cannot silently move a run."""
    import json

    return tuple(sorted(f"{k}={json.dumps(v, sort_keys=True)}" for k, v in flatten(overrides or {}).items()
                        if v is not None and k not in BUDGET_FIELDS))


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _set_dotted(data, f"{key}.{k}", v)
        return
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        if part not in node or not isinstance(node[part], dict):
            raise ValueError(f"unknown config key '{key}': '{'.'.join(parts[: i + 1])}' is not a section "
                             f"(sections: model, train, contrastive, eval)")
        node = node[part]
    if parts[-1] not in node:
        allowed = ", ".join(sorted(node))
        raise ValueError(f"unknown config key '{key}'; allowed here: {allowed}")
    node[parts[-1]] = value


def parse_set_option(item: str) -> tuple[str, Any]:
    """``train.lr=1e-4`` -> (``train.lr``, 1e-4), the value parsed as YAML (numbers, bools, lists)."""
    import yaml

    if "=" not in item:
        raise ValueError(f"--set expects KEY=VALUE (e.g. train.lr=1e-4), got '{item}'")
    key, raw = item.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def load_config_file(path: str) -> dict[str, Any]:
    import json
    from pathlib import Path

    import yaml

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"config file '{path}' does not exist")
    text = p.read_text()
    data = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    if not isinstance(data, dict):
        raise ValueError(f"config file '{path}' must hold a mapping of RunConfig fields")
    return data


def resolve_device(device: str) -> str:
    """The torch device a run's `device` means in this process, reserving nothing: 'auto' is
    'cuda' where torch sees a CUDA device, else 'cpu' (`condt.devices.choose_device` says why,
    and takes a scheduler's GPU reservation into account)."""
    from condt.devices import choose_device

    return choose_device(device).device
