"""The paper's numbers in condt/paper.py are complete and equal the paper's text."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from condt import paper
from condt.config import VARIANTS
from condt.data.catalog import DATASETS
from condt.presets import PAPER_TARGETS
from condt.records import RunRecord
from condt.tables.cells import belongs_to

PAPER_TEXT = Path(__file__).resolve().parents[3] / "shared" / "paper" / "condt-paper.txt"
CELL = re.compile(r"([\d.]+)±([\d.]+)")


def test_every_table_is_complete_with_our_names():
    assert paper.table_datasets("gym") == tuple(
        f"{env}-{q}" for q in ("medium", "medium-replay", "medium-expert")
        for env in ("hopper", "halfcheetah", "walker2d"))
    assert paper.table_datasets("atari") == ("breakout", "qbert", "pong", "seaquest")
    assert paper.table_datasets("adroit") == ("pen", "hammer", "relocate")
    assert paper.table_variants("gym") == VARIANTS
    assert paper.table_variants("atari") == VARIANTS
    assert paper.table_variants("adroit") == ("dt", "dt_prod", "condt_wo_prod", "condt")
    for table in paper.RESULT_TABLES:
        for dataset in paper.table_datasets(table):
            assert dataset in DATASETS and DATASETS[dataset].domain == table
            for variant in paper.table_variants(table):
                cell = paper.paper_cell(table, dataset, variant)
                assert cell is not None and cell.mean > 0 and cell.se is not None and cell.se > 0
    assert set(paper.OVERHEAD) == set(DATASETS)
    assert paper.table_variants("overhead") == ("dt", "dt_prod", "condt_wo_prod", "condt", "condt_pretrain")


def test_sample_cells_equal_the_paper_text():
    # Copied by hand from Tables 1, 2, 3 and 7 of the paper.
    assert paper.paper_cell("gym", "hopper-medium", "condt") == paper.PaperCell(2403, 30.6)
    assert paper.paper_cell("gym", "hopper-medium-replay", "dt_rot") == paper.PaperCell(13.6, 0.07)
    assert paper.paper_cell("gym", "walker2d-medium-replay", "dt") == paper.PaperCell(2988, 114)
    assert paper.paper_cell("gym", "walker2d-medium-expert", "condt") == paper.PaperCell(5011, 1.44)
    assert paper.paper_cell("gym", "halfcheetah-medium-expert", "dt_rot") == paper.PaperCell(8956, 189)
    assert paper.paper_cell("atari", "qbert", "condt_wo_prod") == paper.PaperCell(10735, 346)
    assert paper.paper_cell("atari", "pong", "dt_rot") == paper.PaperCell(11, 0.59)
    assert paper.paper_cell("atari", "breakout", "dt") == paper.PaperCell(48.8, 6.69)
    assert paper.paper_cell("adroit", "hammer", "condt_wo_prod") == paper.PaperCell(16078, 98)
    assert paper.paper_cell("adroit", "pen", "dt_rot") is None  # Table 3 has no DT+Rot
    assert paper.paper_cell("overhead", "hopper-medium-replay", "dt_prod") == paper.PaperCell(214.47)
    assert paper.paper_cell("overhead", "pong", "condt") is None  # an "X" cell
    assert paper.OVERHEAD["qbert"].condt_pretrain_gain_pct == -6.31
    assert paper.OVERHEAD_AVERAGE.condt_gain_pct == 23.01
    assert paper.TARGET_RETURNS["qbert"] == 14000 and paper.TARGET_RETURNS["relocate"] == 4500


def _lines_between(text: str, start: str, end: str) -> list[str]:
    body = text[text.index(start):]
    return body[:body.index(end)].splitlines()[1:]


@pytest.mark.skipif(not PAPER_TEXT.is_file(), reason="the paper's text is not checked out beside the repo")
def test_every_cell_equals_the_paper_text():
    text = PAPER_TEXT.read_text()
    gym_lines = [ln for ln in _lines_between(text, "Dataset\tEnv.\tDT [20]", "Table 1:") if CELL.search(ln)]
    for dataset, line in zip(paper.table_datasets("gym"), gym_lines, strict=True):
        cells = [paper.PaperCell(float(m), float(s)) for m, s in CELL.findall(line)]
        assert cells == [paper.GYM[dataset][v] for v in VARIANTS], dataset
    for table, start, end in (("atari", "Env.\tTarget g_t\tDT [20]\tDT+Rot", "Table 2: Baseline"),
                              ("adroit", "Env.\tTarget g_t\tDT [20]\tDT+Prod", "Table 3: The Adroit")):
        lines = [ln for ln in _lines_between(text, start, end) if CELL.search(ln)]
        for dataset, line in zip(paper.table_datasets(table), lines, strict=True):
            name, target = line.split("\t")[:2]
            assert name.lower() == dataset and float(target) == paper.TARGET_RETURNS[dataset]
            cells = [paper.PaperCell(float(m), float(s)) for m, s in CELL.findall(line)]
            assert cells == [paper.TABLES[table][dataset][v] for v in paper.table_variants(table)]
    rows = [ln for ln in _lines_between(text, "Experiment\tDT\tDT+Prod", "Table 7:") if ln.strip()]
    for line in rows:
        name, *numbers = line.split("\t")
        values = [None if x.strip() == "X" else float(x) for x in numbers]
        name = re.sub(r"-(replay|expert)$", r"-medium-\1", name.lower())  # "hopper-replay"
        row = paper.OVERHEAD_AVERAGE if name == "average" else paper.OVERHEAD[name]
        assert values == [row.dt, row.dt_prod, row.condt_wo_prod, row.condt, row.condt_pretrain,
                          row.condt_gain_pct, row.condt_pretrain_gain_pct], name
    assert len(rows) == len(paper.OVERHEAD) + 1


def test_table7_gains_follow_from_its_minutes():
    for dataset, row in paper.OVERHEAD.items():
        for column in ("condt", "condt_pretrain"):
            if row.minutes(column) is None:
                assert row.gain_pct(column) is None
                continue
            computed = 100 * (row.minutes(column) - row.dt) / row.dt
            assert computed == pytest.approx(row.gain_pct(column), abs=0.015), (dataset, column)


def test_claims_cover_every_cell_where_condt_beats_dt():
    assert len(paper.CLAIMS) == 16  # 9 gym + 4 Atari + 3 Adroit: ConDT > DT everywhere
    for c in paper.CLAIMS:
        cells = paper.TABLES[c.table][c.dataset]
        assert (c.better, c.than) == ("condt", "dt") and cells["condt"].mean > cells["dt"].mean
    # DT+Rot beats DT in two cells only; Table 3 has no DT+Rot column.
    assert {(c.table, c.dataset) for c in paper.cell_claims("dt_rot", "dt")} == {
        ("gym", "halfcheetah-medium"), ("atari", "qbert")}


def test_abstract_average_gains_match_the_tables():
    for claim in paper.AVERAGE_GAIN_CLAIMS:
        cells = paper.TABLES[claim.table]
        gains = [100 * (c["condt"].mean - c["dt"].mean) / c["dt"].mean for c in cells.values()]
        assert np.mean(gains) == pytest.approx(claim.gain_pct, abs=1.0), claim.table


def test_target_returns_agree_with_the_presets():
    assert paper.TARGET_RETURNS == PAPER_TARGETS


def test_unknown_table_is_a_clear_error():
    with pytest.raises(KeyError, match="tables: gym, atari, adroit, overhead"):
        paper.table_datasets("mujoco")
    # which table a run's dataset belongs to, as the tables decide it
    assert [t for t in paper.RESULT_TABLES if belongs_to(RunRecord("pen", "dt", 0), t)] == ["adroit"]
    assert not any(belongs_to(RunRecord("nope", "dt", 0), t) for t in paper.RESULT_TABLES)
