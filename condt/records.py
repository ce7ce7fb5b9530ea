"""The records that cross layers, in one home: plain dataclasses, no Ray, torch or web at import.

* A trial between the controller and its worker: `TrialSpec` (what to run), `TrialState` (what
  `poll()` answers) and `TrialOutcome` (what a finished trial hands back for the results tables).
  The worker (`worker.trial`) fills them; the service's scheduler and transitions read them.
* A finished run as the results tables read it: `RunRecord`, with its `Budget`. The service
  builds them once from its database rows (`service.results.run_record`); `condt.tables` reads
  them typed. A budget is text only at the edges: `Budget.key()` / `Budget.parse()` for the API's
  query parameters and JSON, and the exports.

The names of the MLflow metrics and tags these records are read from are `condt.mlflow_names`.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from condt import mlflow_names as names
from condt.config import RunConfig, recipe_overrides

# -- budgets ------------------------------------------------------------------------------------
UNKNOWN_BUDGET = "unknown"  # the key of a run stored without a resolved config (no budget to tell)


RECIPE_ID = re.compile(r"^r[0-9a-f]{8}$")
# the API's ``budget`` parameter: "auto", "unknown" or a main budget's key
BUDGET_PATTERN = r"^(auto|unknown|[a-z]+/\d+/\d+(/r[0-9a-f]{8})?)$"


def recipe_id(recipe: Sequence[str]) -> str:
    """A short stable name for a set of recipe overrides (`condt.config.recipe_overrides`), "r"
    and 8 hex digits: the last part of a budget's key; empty for the preset's own recipe."""
    return "r" + hashlib.sha256("\n".join(recipe).encode()).hexdigest()[:8] if recipe else ""


def _key_parts(key: str, n: int, form: str) -> tuple[list[str], str]:
    """The numeric parts of a budget key and its recipe id (empty when it has none)."""
    parts = key.split("/")
    rid = ""
    if len(parts) == n + 1 and RECIPE_ID.match(parts[-1]):
        rid = parts.pop()
    if len(parts) != n or not parts[0] or not all(p.isdigit() for p in parts[1:]):
        raise ValueError(f"budget '{key}' is not of the form {form}[/recipe] (e.g. "
                         f"{'paper/100000/0/10' if n == 4 else 'paper/100000/10'}, or with a recipe "
                         "id: .../r1a2b3c4d)")
    return parts, rid


def recipe_label(recipe: Sequence[str], rid: str) -> str:
    """What a budget's label adds for a changed recipe: the overrides, or their id where only the
    key is known."""
    if not rid:
        return ""
    return f"; recipe changed: {', '.join(recipe)}" if recipe else f"; recipe changed ({rid})"


@dataclass(frozen=True)
class MainBudget:
    """A budget without its pre-training part: what makes two cells comparable (the baselines
    never pre-train) and what a results page's budget control picks."""

    fidelity: str
    steps: int
    eval_episodes: int
    recipe_id: str = ""  # `recipe_id` of the runs' recipe overrides; empty: the preset's recipe
    recipe: tuple[str, ...] = field(default=(), compare=False)  # those overrides, where known

    def key(self) -> str:
        """``fidelity/main steps/episodes[/recipe id]``, the form of the API's ``budget`` parameter."""
        return (f"{self.fidelity}/{self.steps}/{self.eval_episodes}"
                + (f"/{self.recipe_id}" if self.recipe_id else ""))

    @classmethod
    def parse(cls, key: str) -> MainBudget:
        (fidelity, steps, episodes), rid = _key_parts(key, 3, "fidelity/steps/episodes")
        return cls(fidelity, int(steps), int(episodes), rid)

    @property
    def size(self) -> tuple[int, int]:
        return self.steps, self.eval_episodes

    def label(self) -> str:
        return (f"{self.steps:,} main steps, {self.eval_episodes} eval episodes ({self.fidelity})"
                + recipe_label(self.recipe, self.recipe_id))


@dataclass(frozen=True)
class Budget:
    """How much training a run's number cost: the fidelity preset, main steps, pre-training
    steps and evaluation episodes; and whether its sweep changed the preset's recipe (`recipe`:
    the overrides outside `condt.config.BUDGET_FIELDS`, e.g. an ablation switch or a model size).
    Runs of different recipes are different budgets: they never share a cell or a comparison."""

    fidelity: str
    steps: int
    pretrain_steps: int = 0
    eval_episodes: int = 0
    recipe_id: str = ""
    recipe: tuple[str, ...] = field(default=(), compare=False)

    @classmethod
    def of(cls, config: RunConfig, overrides: dict[str, Any] | None = None) -> Budget:
        """A resolved config's budget; `overrides`: its sweep's ``config`` as submitted. A run
        that pre-trained a cell its preset trains in parallel (what a grid-wide
        ``train.pretrain_steps`` did before it was a budget only) has a changed recipe too."""
        from condt.presets import preset_pretrains

        recipe = recipe_overrides(overrides)
        pretrain = int(config.train.pretrain_steps or 0)
        if pretrain and not preset_pretrains(config.dataset, config.variant, config.fidelity):
            recipe = tuple(sorted((*recipe, f"train.pretrain_steps={pretrain}")))
        return cls(config.fidelity, int(config.train.steps), int(config.train.pretrain_steps or 0),
                   int(config.eval.episodes), recipe_id(recipe), recipe)

    @property
    def main(self) -> MainBudget:
        return MainBudget(self.fidelity, self.steps, self.eval_episodes, self.recipe_id, self.recipe)

    @property
    def total_steps(self) -> int:
        return self.steps + self.pretrain_steps

    @property
    def size(self) -> tuple[int, int, int]:
        """What "larger" means between budgets: total steps, then episodes, then pre-training."""
        return self.total_steps, self.eval_episodes, self.pretrain_steps

    def key(self) -> str:
        """``fidelity/main steps/pre-training steps/episodes[/recipe id]``, as the API's JSON shows it."""
        return (f"{self.fidelity}/{self.steps}/{self.pretrain_steps}/{self.eval_episodes}"
                + (f"/{self.recipe_id}" if self.recipe_id else ""))

    @classmethod
    def parse(cls, key: str) -> Budget:
        (fidelity, steps, pretrain, episodes), rid = _key_parts(key, 4, "fidelity/steps/pretrain/episodes")
        return cls(fidelity, int(steps), int(pretrain), int(episodes), rid)


# -- a finished run, as the tables read it --------------------------------------------------------
@dataclass(frozen=True)
class RunRecord:
    """One training seed's run: its evaluations, budget and provenance (where its data came from,
    the bundle it was imported in, the commit it ran at). ``budget`` is None for a run whose config
    was stored unresolved (its budget is unknown)."""

    dataset: str
    variant: str
    seed: int
    eval_history: Sequence[float | None] = ()  # eval/return_mean at each evaluation
    normalized_history: Sequence[float | None] = ()  # eval/normalized_mean, when logged
    eval_steps: Sequence[int] = ()  # the main step of each evaluation
    budget: Budget | None = None
    pretrain_steps: int = 0
    total_seconds: float | None = None  # time/total_seconds: training + evaluation
    dataset_source: str | None = None
    domain: str | None = None  # for a dataset outside the catalog
    target_return: float | None = None  # the g_1 the evaluations were conditioned on
    # the state probe's summary metrics (`mlflow_names.PROBE_SUMMARY_METRICS`): name -> (step, value)
    probe_history: Mapping[str, Sequence[tuple[int, float]]] = field(default_factory=dict)
    run_id: int | None = None
    origin: str | None = None  # a run that ran elsewhere: the name of the bundle it came in; None: here
    commit: str | None = None  # the commit it ran at (its MLflow ``git_sha`` tag); None: not recorded

    @property
    def state_r2_history(self) -> Sequence[tuple[int, float]]:
        """The classic probe's course: the GPT's input token read linearly (`PROBE_STATE_R2`)."""
        return self.probe_history.get(names.PROBE_STATE_R2, ())


# -- a trial between the controller and its worker ------------------------------------------------
Phase = Literal["starting", "preparing", "running", "succeeded", "failed", "cancelled"]
TERMINAL_PHASES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})


@dataclass(frozen=True)
class TrialSpec:
    """Everything a worker needs to run (or resume) one trial. Plain data, sent over Ray."""

    key: str  # unique per trial across controllers: "<controller instance>/<run id>"
    config: RunConfig  # resolved by the controller at submission
    checkpoint_dir: str
    mlflow_run_id: str | None = None  # known after the first attempt created the run
    num_cpus: int = 1  # torch threads; the Ray actor reserves as many CPUs
    env: dict[str, str] = field(default_factory=dict)  # CONDT_HOME, MLFLOW_TRACKING_URI
    tags: dict[str, str] = field(default_factory=dict)  # extra MLflow tags (sweep and run ids)
    submitted_at: float | None = None  # time.time() when the controller submitted it (its start's origin)


@dataclass
class TrialOutcome:
    """What a finished trial hands the controller for the results tables."""

    eval_history: list[float | None]  # eval/return_mean at each evaluation, in step order
    normalized_history: list[float | None]
    total_seconds: float
    embeddings: dict[str, Any] | None  # the Fig. 4 export
    dataset_source: str | None = None

    @classmethod
    def from_evals(cls, evals: Sequence[Mapping[str, Any]], total_seconds: float,
                   embeddings: dict[str, Any] | None, dataset_source: str | None) -> TrialOutcome:
        """The one construction: from the trial's evaluations in step order, each a mapping of
        metric names (`condt.mlflow_names`) to values, as `condt.train.TrainResult.evals` holds
        them and as the MLflow run's histories give them back."""
        return cls([e.get(names.EVAL_RETURN) for e in evals], [e.get(names.EVAL_NORMALIZED) for e in evals],
                   total_seconds, embeddings, dataset_source)


@dataclass
class TrialState:
    """What `poll()` returns: a snapshot, safe to pickle."""

    phase: Phase = "starting"
    step: int = 0
    total_steps: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)  # latest value of each, this attempt
    metric_steps: dict[str, int] = field(default_factory=dict)  # the step each latest value is of
    mlflow_run_id: str | None = None
    dataset_source: str | None = None
    resumed_from_step: int | None = None  # step this attempt started from (0: a fresh start)
    checkpoint_step: int | None = None
    torch_threads: int | None = None  # what the trial's process really uses
    runtime: dict[str, Any] | None = None  # `condt.train.Trainer.runtime`: CPU kernels, B_C
    outcome: TrialOutcome | None = None  # once succeeded
    error: str | None = None
    traceback: str | None = None
    pid: int = field(default_factory=os.getpid)
    # the trial's place among the trials its process ran (1: the process started for it; 2 and
    # later: a warm process that had run others, whose start skips the imports)
    process_trial: int = 1
    started_at: float = field(default_factory=time.time)
    finished_at: float | None = None

    @property
    def done(self) -> bool:
        return self.phase in TERMINAL_PHASES
