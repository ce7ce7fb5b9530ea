"""Budgets in the tables: which budget a cell shows, how it is described, what compares.

A cell never averages runs of different budgets (`condt.records.Budget`): it takes one, by
default the largest with at least two seeds, and reports it with its fraction of the paper's
protocol. Two cells compare only when their runs had the same main budget (pre-training apart:
the baselines never pre-train). The API's ``budget`` parameter is text; `parse_selector` reads it.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, Literal, TypeVar

from condt.config import VARIANTS
from condt.data.catalog import DATASETS
from condt.records import UNKNOWN_BUDGET, Budget, MainBudget, recipe_label

AUTO_BUDGET = "auto"
PRESETS_SHOWN = ("auto", "paper", "reference")
# which budget each cell shows: "auto" (its largest with 2+ seeds), a main budget, or the runs
# whose budget is unknown (stored unresolved)
Selector = MainBudget | Literal["auto", "unknown"]
V = TypeVar("V")


def parse_selector(text: str) -> Selector:
    """The API's ``budget`` parameter: "auto", "unknown" or a main budget's key."""
    if text in (AUTO_BUDGET, UNKNOWN_BUDGET):
        return text  # type: ignore[return-value]
    return MainBudget.parse(text)


def selector_key(selector: Selector) -> str:
    return selector.key() if isinstance(selector, MainBudget) else selector


def main_key(budget: Budget | MainBudget | None) -> str:
    """A budget's main part as the API's key ("unknown" for a run without one)."""
    if budget is None:
        return UNKNOWN_BUDGET
    return (budget.main if isinstance(budget, Budget) else budget).key()


def fidelity_of(budget: Budget | None) -> str | None:
    return None if budget is None else budget.fidelity


def size(budget: Budget | None) -> tuple[int, int, int]:
    """Larger first means more steps, then more episodes, then more pre-training; unknown last."""
    return (-1, -1, -1) if budget is None else budget.size


def _prefer_paper(budget: Budget | None) -> tuple[int, int, int, int]:
    """Largest first; between equal sizes the paper preset first."""
    return (*size(budget), int(fidelity_of(budget) == "paper"))


def choose(cell: Mapping[Budget | None, Mapping[int, V]], selector: Selector,
           preset: str = "auto") -> tuple[Budget | None, ...]:
    """The budget a cell shows, as a tuple of one (empty when none fits): with `selector` "auto"
    the largest with 2+ seeds (else the largest; the paper preset before the reference one at
    equal sizes; a changed recipe only where the cell has no run of the preset's own); else the
    largest whose main budget is `selector`. `preset` "paper" or "reference" keeps only that
    preset's runs."""
    if isinstance(selector, str) and selector not in (AUTO_BUDGET, UNKNOWN_BUDGET):
        raise ValueError(f"budget selector '{selector}': pass 'auto', 'unknown' or a MainBudget "
                         "(condt.tables.parse_selector reads the API's text)")
    keys = sorted(cell, key=_prefer_paper, reverse=True)
    if preset != "auto":
        keys = [k for k in keys if fidelity_of(k) == preset]
    if selector != AUTO_BUDGET:
        want = None if selector == UNKNOWN_BUDGET else selector
        keys = [k for k in keys if (None if k is None else k.main) == want]
        return tuple(keys[:1])
    own = [k for k in keys if k is None or not k.recipe_id]  # the preset's recipe
    keys = own or keys
    return tuple(next(([k] for k in keys if len(cell[k]) >= 2), keys[:1]))


@functools.lru_cache(maxsize=None)
def paper_protocol(dataset: str, variant: str) -> tuple[int, int] | None:
    """(training steps, evaluation episodes) of the paper's protocol for this cell: Tables 5-6
    and App. 3 as the paper preset resolves them (Atari at DQN-replay's 500k transitions)."""
    from condt.config import RunConfig
    from condt.presets import resolve

    if dataset not in DATASETS or variant not in VARIANTS:
        return None
    cfg = resolve(RunConfig(dataset=dataset, variant=variant, fidelity="paper"))
    return cfg.train.total_steps, int(cfg.eval.episodes)


def describe_budget(budget: Budget | None, dataset: str, variant: str) -> dict[str, Any] | None:
    """``{key, main, fidelity, steps, pretrain_steps, eval_episodes, paper_steps, paper_episodes,
    fraction, short, label}`` for a cell's budget, as the API's rows show it; ``fraction`` = its
    steps / the paper's."""
    if budget is None:
        return None
    out: dict[str, Any] = {"key": budget.key(), "main": budget.main.key(), "fidelity": budget.fidelity,
                           "steps": budget.steps, "pretrain_steps": budget.pretrain_steps,
                           "eval_episodes": budget.eval_episodes, "recipe": list(budget.recipe),
                           "recipe_id": budget.recipe_id or None}
    protocol = paper_protocol(dataset, "condt" if variant == "condt_pretrain" else variant)
    label = f"{budget.steps:,}" + (f" + {budget.pretrain_steps:,} pre-train" if budget.pretrain_steps else "")
    label += f" steps, {budget.eval_episodes} eval episodes"
    recipe = recipe_label(budget.recipe, budget.recipe_id)
    if protocol is None:
        out.update(paper_steps=None, paper_episodes=None, fraction=None, short=None, label=label + recipe)
        return out
    paper_steps, paper_episodes = protocol
    fraction = budget.total_steps / paper_steps if paper_steps else None
    short = bool(fraction is not None and fraction < 1.0) or budget.eval_episodes < paper_episodes
    if fraction is not None:
        label += f" ({percent(fraction)} of the paper's {paper_steps:,} steps)"
    label += recipe
    out.update(paper_steps=paper_steps, paper_episodes=paper_episodes, fraction=fraction,
               short=short, label=label)
    return out


def percent(fraction: float) -> str:
    pct = 100.0 * fraction
    return f"{pct:.0f} %" if pct >= 10 else f"{pct:.2g} %"


def budget_choices(mains: Mapping[MainBudget | None, int]) -> list[dict[str, Any]]:
    """``[{key, runs, label}]`` of the main budgets present (with their run counts), largest
    first: the choices of a view control."""
    ordered = sorted(mains, key=lambda m: (-1, -1) if m is None else m.size, reverse=True)
    return [{"key": main_key(m), "runs": mains[m],
             "label": "budget unknown" if m is None else m.label()} for m in ordered]


def comparable(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool:
    """Two cells (API rows) compare when their runs had the same main budget (or one is
    unknown to both)."""
    ka = (a or {}).get("budget") or {}
    kb = (b or {}).get("budget") or {}
    return ka.get("main") == kb.get("main")
