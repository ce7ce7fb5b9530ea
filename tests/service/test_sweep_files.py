"""sweeps/*.json: each is a valid body of POST /api/sweeps; the paper-protocol files are exactly
the paper's grids (its variants, datasets and three seeds, every field from the presets)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from condt import paper
from condt.config import RunConfig, flatten
from service.api.schemas.requests import SweepCreate

SWEEPS = Path(__file__).resolve().parents[2] / "sweeps"
FILES = sorted(SWEEPS.glob("*.json"))
PAPER_GRIDS = {"table1-gym.json": "gym", "table2-atari.json": "atari", "table3-adroit.json": "adroit"}


def test_the_repo_has_the_three_paper_grids_and_a_short_hopper_block():
    names = {f.name for f in FILES}
    assert set(PAPER_GRIDS) | {"table1-hopper-short.json", "hopper-smoke.json"} <= names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_every_sweep_file_is_a_valid_payload(path):
    body = json.loads(path.read_text())
    SweepCreate.model_validate(body)
    RunConfig().with_overrides(body.get("config", {}))


@pytest.mark.parametrize("name,table", PAPER_GRIDS.items())
def test_the_paper_grids_are_the_papers_tables(name, table):
    body = json.loads((SWEEPS / name).read_text())
    assert body["config"] == {} and body["fidelity"] == "paper"
    assert body["variants"] == list(paper.table_variants(table))
    assert body["datasets"] == list(paper.table_datasets(table))
    assert body["seeds"] == list(range(paper.PAPER_SEEDS))


def test_the_short_hopper_block_scales_the_warmup_with_its_budget():
    body = json.loads((SWEEPS / "table1-hopper-short.json").read_text())
    assert body["datasets"] == ["hopper-medium", "hopper-medium-replay", "hopper-medium-expert"]
    assert len(body["variants"]) == 5 and len(body["seeds"]) >= 3
    flat = flatten(body["config"])
    paper_steps, paper_warmup = 100_000, 10_000  # Table 6 for hopper; the DT warmup
    assert flat["train.warmup_steps"] == paper_warmup * flat["train.steps"] // paper_steps


def test_the_search_file_makes_six_configurations_of_beta_and_tau():
    from service.search.searchers import expand

    payload = SweepCreate.model_validate(json.loads((SWEEPS / "hopper-search.json").read_text()))
    configs = expand(payload.search.model_dump())
    assert len(configs) == payload.configurations() == 6
    assert sorted({c["train.beta"] for c in configs}) == [0.1, 0.5, 1.0]
    assert all(0.02 <= c["contrastive.temperature"] <= 1.0 for c in configs)


@pytest.mark.parametrize("name", ["table1-hopper-3pct.json", "table1-hopper-3pct-reference.json",
                                  "table1-hopper-presets.json"])
def test_the_3pct_blocks_scale_the_warmup_and_keep_the_codes_pretraining_lr(name):
    from condt.data.registry import DatasetFacts
    from condt.experiment import resolve_config
    from condt.train import learning_rates
    from service.plan import run_config

    payload = SweepCreate.model_validate(json.loads((SWEEPS / name).read_text()))
    flat = flatten(payload.config)
    assert flat["train.steps"] >= 3000 and flat["train.pretrain_steps"] >= 3000
    assert flat["train.warmup_steps"] == 10_000 * flat["train.steps"] // 100_000
    facts = DatasetFacts("hopper-medium", 1_000_000, 1000, "generated:x")
    for fidelity in payload.fidelities():
        cfg = resolve_config(run_config(payload, "condt", "hopper-medium", 0, None, fidelity), facts)
        emb_lr = learning_rates(cfg.train, 0)[0]
        # the paper pre-trains at Table 6's 6e-3; the code's LambdaLR at 6e-3 / 10,000 at any budget
        assert emb_lr == pytest.approx(6e-3 if fidelity == "paper" else 0.00603217 / 10_000)
    if name == "table1-hopper-presets.json":
        assert payload.fidelities() == ["paper", "reference"] and len(payload.variants) == 5


@pytest.mark.parametrize("env", ["hopper", "halfcheetah", "walker2d"])
def test_the_1pct_blocks_pretrain_exactly_the_cells_whose_recipe_pretrains(env):
    """`train.pretrain_steps` is the block's budget, not a recipe: it shortens the pre-training
    of the cells that have one and gives none to halfcheetah-medium, which Table 6 trains in
    parallel (L_ConDT with beta = 0.01, no pre-training), under either preset."""
    from condt.data.registry import DatasetFacts
    from condt.experiment import resolve_config
    from condt.records import Budget
    from service.plan import run_config

    for suffix in ("", "-reference"):
        body = json.loads((SWEEPS / f"table1-{env}-1pct{suffix}.json").read_text())
        payload = SweepCreate.model_validate(body)
        for dataset in payload.datasets:
            facts = DatasetFacts(dataset, 1_000_000, 1000, "generated:x")
            for variant in payload.variants:
                cfg = resolve_config(run_config(payload, variant, dataset, 0, None, payload.fidelities()[0]),
                                     facts)
                pretrains = variant in ("condt", "condt_wo_prod") and dataset != "halfcheetah-medium"
                assert cfg.train.pretrain_steps == (1000 if pretrains else 0), (dataset, variant, suffix)
                if dataset == "halfcheetah-medium" and variant == "condt":
                    assert cfg.train.beta == pytest.approx(0.01)  # Table 6: parallel, beta 0.01
                assert Budget.of(cfg, payload.config).recipe_id == ""  # the preset's own recipe
    # a run made before this rule (pre-trained where the recipe trains in parallel) is a changed recipe
    legacy = resolve_config(RunConfig(dataset="halfcheetah-medium", variant="condt",
                                      train={"steps": 1000, "pretrain_steps": 1000}),
                            DatasetFacts("halfcheetah-medium", 1_000_000, 1000, "generated:x"))
    assert legacy.train.pretrain_steps == 1000
    assert Budget.of(legacy, {"train": {"steps": 1000, "pretrain_steps": 1000}}).recipe == (
        "train.pretrain_steps=1000",)
