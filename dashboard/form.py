"""What the sweep form offers: variants with the paper's names, datasets grouped by domain,
the training-budget fields (each one `RunConfig` field) and presets such as "Table 1 row".

The form builds the same `SweepCreate` payload as a REST client and POSTs it to
``/api/sweeps``; validation is the API's alone, so the page shows the API's own 422 messages.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from condt import paper
from condt.config import FIDELITIES, VARIANT_LABELS, VARIANTS, flatten
from condt.data.catalog import DATASETS, DOMAINS

DOMAIN_LABELS = {"gym": "OpenAI Gym / MuJoCo (Table 1)", "atari": "Atari (Table 2)",
                 "adroit": "Adroit hand (Table 3)"}
FIDELITY_HELP = {"paper": "the paper's hyperparameters (Tables 4-6, App. 3)",
                 "reference": "what the authors' code does (docs/fidelity.md)"}

# Training budget: (RunConfig field, label, help). Blank means the preset for each dataset.
BUDGET_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("train.steps", "Training steps", "main-phase gradient steps per run"),
    ("train.pretrain_steps", "Pre-training steps", "L_SimRCRL-only steps first (ConDT variants only)"),
    ("train.batch_size", "Batch size", "B"),
    ("train.log_every", "Log every", "steps between loss and similarity points"),
    ("eval.every", "Evaluate every", "steps between evaluations"),
    ("eval.episodes", "Evaluation episodes", "episodes per evaluation"),
)


def variant_choices() -> list[dict[str, str]]:
    return [{"value": v, "label": VARIANT_LABELS[v]} for v in VARIANTS]


def dataset_groups(choices: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """`service.results.dataset_choices()` as groups per domain in the paper's order. Accepts
    flat rows ``{name, domain, available, source, ...}`` or groups ``{domain, datasets: [...]}``."""
    rows: list[Mapping[str, Any]] = []
    for c in choices:
        if "datasets" in c and "name" not in c:
            rows.extend({"domain": c.get("domain"), **d} for d in c["datasets"])
        else:
            rows.append(c)
    by_domain: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        domain = r.get("domain") or (DATASETS[r["name"]].domain if r["name"] in DATASETS else "other")
        by_domain.setdefault(domain, []).append(r)
    order = list(DOMAINS) + sorted(set(by_domain) - set(DOMAINS))
    return [{"domain": d, "label": DOMAIN_LABELS.get(d, d), "datasets": by_domain[d]}
            for d in order if d in by_domain]


def presets(groups: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Form presets: one "Table N row" per dataset of Tables 1-3 (the table's variants, the
    paper's three seeds, the paper's budget) and a quick smoke test on an available dataset."""
    available = [d["name"] for g in groups for d in g["datasets"] if d.get("available")]
    quick = available[0] if available else "hopper-medium"
    out: list[dict[str, Any]] = [{
        "id": "smoke", "group": "Quick", "label": f"Smoke test: DT vs ConDT on {quick}, 1 seed, 200 steps",
        "variants": ["dt", "condt"], "datasets": [quick], "seeds": [0], "fidelity": "paper",
        "budget": {"train.steps": 200, "train.pretrain_steps": 0, "train.log_every": 50,
                   "eval.every": 100, "eval.episodes": 2}}]
    out.append({
        "id": "fig4", "group": "Quick", "label": f"Fig. 3/4 probe: all five variants on {quick}, 1 seed",
        "variants": list(VARIANTS), "datasets": [quick], "seeds": [0], "fidelity": "paper",
        "budget": {"train.steps": 500, "train.pretrain_steps": 100, "train.log_every": 50,
                   "eval.every": 250, "eval.episodes": 3}})
    number = {"gym": 1, "atari": 2, "adroit": 3}
    for table in paper.RESULT_TABLES:
        variants = [v for v in paper.table_variants(table) if v in VARIANTS]
        for dataset in paper.table_datasets(table):
            out.append({"id": f"{table}:{dataset}", "group": f"Table {number[table]} rows (paper budget)",
                        "label": f"Table {number[table]} row: {dataset}, "
                                 f"{len(variants)} variants x {paper.PAPER_SEEDS} seeds",
                        "variants": variants, "datasets": [dataset],
                        "seeds": list(range(paper.PAPER_SEEDS)), "fidelity": "paper", "budget": {}})
    return out


def sweep_file_presets(directory: Path | None) -> list[dict[str, Any]]:
    """The sweep files of `directory` (``*.json``, each a POST /api/sweeps body) as form presets:
    the budget fields it sets, and its other config keys as override lines. A file that is not
    a sweep is left out (the CLI and the API say what is wrong with it)."""
    if directory is None or not Path(directory).is_dir():
        return []
    budget_keys = {key for key, _, _ in BUDGET_FIELDS}
    out = []
    for path in sorted(Path(directory).glob("*.json")):
        try:
            body = json.loads(path.read_text())
            flat = flatten(body.get("config") or {})
            preset = {"id": f"file:{path.stem}", "group": f"Sweep files ({Path(directory).name}/)",
                      "label": f"{path.name}: {body.get('name') or path.stem}",
                      "name": body.get("name"), "variants": list(body["variants"]),
                      "datasets": list(body["datasets"]), "seeds": list(body["seeds"]),
                      "fidelity": body.get("fidelity", "paper"),
                      "budget": {k: v for k, v in flat.items() if k in budget_keys},
                      "overrides": [f"{k}={json.dumps(v)}" for k, v in flat.items() if k not in budget_keys],
                      "search": body.get("search")}
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
        out.append(preset)
    return out


def paper_budget() -> list[dict[str, Any]]:
    """The preset budget per dataset (ConDT, paper fidelity): what a blank field means."""
    from condt.presets import preset_summary

    out = []
    for name in DATASETS:
        flat = preset_summary(name, "condt", "paper")
        out.append({"dataset": name, **{key: flat.get(key) for key, _, _ in BUDGET_FIELDS}})
    return out


def fidelity_choices() -> list[dict[str, str]]:
    return [{"value": f, "help": FIDELITY_HELP.get(f, "")} for f in FIDELITIES]
