"""The numbers the paper reports, transcribed exactly, for side-by-side tables and verdicts.

Sources (the paper, Konan et al., "Contrastive Decision Transformers", CoRL 2022):

* Table 1: gym locomotion, 9 datasets x 5 variants, mu +- SE of the return (3 seeds, §5.1).
* Table 2: Atari, 4 games x 5 variants, plus the evaluation target g_t.
* Table 3: Adroit, 3 tasks x 4 variants (the paper ran no DT+Rot here), plus the target g_t.
* Table 7 (supplement §4): combined training + evaluation time in minutes per run; "X" cells are
  ``None``. It has no DT+Rot column, and it splits ConDT into parallel ("ConDT") and pre-trained
  ("ConDT Pretrain") runs; we call those columns ``condt`` and ``condt_pretrain``.
* The abstract's average gains of ConDT over DT: 10 % (gym), 39 % (Atari), 20 % (Adroit). They are
  the mean over a table's datasets of (ConDT - DT) / DT, which the tables reproduce (10.7, 38.8,
  19.6).

Names are ours: variants ``dt``, ``dt_rot``, ``dt_prod``, ``condt_wo_prod``, ``condt``; datasets
as in `condt.data.catalog` (Table 7's "hopper-replay" is ``hopper-medium-replay``,
"hopper-expert" is ``hopper-medium-expert``, "Pong" is ``pong``).
"""

from __future__ import annotations

from dataclasses import dataclass

TABLE_NAMES: tuple[str, ...] = ("gym", "atari", "adroit", "overhead")
RESULT_TABLES: tuple[str, ...] = ("gym", "atari", "adroit")
TABLE_TITLES: dict[str, str] = {
    "gym": "Table 1: Open-AI Gym (D4RL) return, mu +- SE",
    "atari": "Table 2: Atari return, mu +- SE",
    "adroit": "Table 3: Adroit HandGrip return, mu +- SE",
    "overhead": "Table 7: training + evaluation time (minutes)",
}
PAPER_SEEDS = 3  # "mean and standard error of the return achieved in three random seeds" (§5.1)


@dataclass(frozen=True)
class PaperCell:
    """One reported number: ``mean`` and its standard error (``None`` where none is reported)."""

    mean: float
    se: float | None = None


def _cells(variants: tuple[str, ...], *pairs: tuple[float, float]) -> dict[str, PaperCell]:
    if len(pairs) != len(variants):
        raise ValueError("one (mean, se) pair per variant")
    return {v: PaperCell(float(m), float(s)) for v, (m, s) in zip(variants, pairs, strict=True)}


_FIVE = ("dt", "dt_rot", "dt_prod", "condt_wo_prod", "condt")
_FOUR = ("dt", "dt_prod", "condt_wo_prod", "condt")  # Table 3 has no DT+Rot

# Table 1, one row per dataset: (mean, SE) for DT, DT+Rot, DT+Prod, ConDT w/o Prod, ConDT.
_GYM_ROWS = {
    "hopper-medium": ((2097, 38.9), (1397, 25.8), (2330, 33.2), (2293, 39.3), (2403, 30.6)),
    "halfcheetah-medium": ((4981, 28.1), (5035, 36.8), (5038, 14.9), (5020, 11.7), (5060, 11.7)),
    "walker2d-medium": ((3466, 56.3), (3453, 55.9), (3521, 30.5), (3609, 44.8), (3545, 49.4)),
    "hopper-medium-replay": ((2393, 43.4), (13.6, 0.07), (2959, 16.3), (2869, 29.2), (3076, 27.7)),
    "halfcheetah-medium-replay": ((4070, 52.4), (703.4, 39.4), (4791, 30.6), (4491, 35.8), (4803, 36.2)),
    "walker2d-medium-replay": ((2988, 114), (968.3, 96.1), (3717, 65.7), (3322, 77.4), (3332, 76.6)),
    "hopper-medium-expert": ((3133, 61.0), (1528, 65.5), (3354, 56.9), (3505, 26.3), (3571, 8.49)),
    "halfcheetah-medium-expert": ((10779, 29.2), (8956, 189), (11021, 62.1), (10821, 49.5), (11218, 14.5)),
    "walker2d-medium-expert": ((4941, 12.9), (1195, 73.4), (4951, 2.61), (4850, 35.6), (5011, 1.44)),
}
# Table 2: (mean, SE) for DT, DT+Rot, DT+Prod, ConDT w/o Prod, ConDT.
_ATARI_ROWS = {
    "breakout": ((48.8, 6.69), (42.7, 2.08), (70.4, 4.73), (67.8, 4.73), (71.1, 2.46)),
    "qbert": ((3763, 348), (6877, 302), (3677, 303), (10735, 346), (6432, 314)),
    "pong": ((16.8, 0.57), (11, 0.59), (16.7, 0.29), (13.2, 0.59), (17.9, 0.48)),
    "seaquest": ((948, 34.7), (880, 32.1), (1018, 32.7), (1364, 29.0), (1250, 27.3)),
}
# Table 3: (mean, SE) for DT, DT+Prod, ConDT w/o Prod, ConDT.
_ADROIT_ROWS = {
    "pen": ((1465, 159), (1883, 192), (1560, 162), (2016, 179)),
    "hammer": ((14036, 446), (16036, 187), (16078, 98), (16364, 210)),
    "relocate": ((4331, 465), (4362, 477), (4483, 402), (4526, 210)),
}
Cells = dict[str, PaperCell]  # variant -> the paper's number
GYM: dict[str, Cells] = {d: _cells(_FIVE, *pairs) for d, pairs in _GYM_ROWS.items()}
ATARI: dict[str, Cells] = {d: _cells(_FIVE, *pairs) for d, pairs in _ATARI_ROWS.items()}
ADROIT: dict[str, Cells] = {d: _cells(_FOUR, *pairs) for d, pairs in _ADROIT_ROWS.items()}

TABLES: dict[str, dict[str, Cells]] = {"gym": GYM, "atari": ATARI, "adroit": ADROIT}

# Evaluation targets by environment: the "Target g_t" columns of Tables 2 and 3 and the gym
# targets stated in §5.1.
TARGET_RETURNS: dict[str, float] = {
    "breakout": 90, "qbert": 14000, "pong": 20, "seaquest": 1150,
    "pen": 4000, "hammer": 12000, "relocate": 4500,
    "hopper": 3600, "halfcheetah": 12000, "walker2d": 5000,
}


# -- Table 7 -----------------------------------------------------------------------------------
OVERHEAD_COLUMNS: tuple[str, ...] = ("dt", "dt_prod", "condt_wo_prod", "condt", "condt_pretrain")
OVERHEAD_LABELS: dict[str, str] = {
    "dt": "DT", "dt_prod": "DT+Prod", "condt_wo_prod": "ConDT w/o Prod", "condt": "ConDT",
    "condt_pretrain": "ConDT Pretrain",
}


@dataclass(frozen=True)
class OverheadRow:
    """One row of Table 7: minutes per run, and ConDT's reported % gain over DT."""

    dt: float
    dt_prod: float
    condt_wo_prod: float
    condt: float | None
    condt_pretrain: float
    condt_gain_pct: float | None
    condt_pretrain_gain_pct: float

    def minutes(self, column: str) -> float | None:
        if column not in OVERHEAD_COLUMNS:
            raise KeyError(f"unknown Table 7 column '{column}'; columns: {', '.join(OVERHEAD_COLUMNS)}")
        return getattr(self, column)

    def gain_pct(self, column: str) -> float | None:
        """The % gain the paper reports (only for the two ConDT columns)."""
        return {"condt": self.condt_gain_pct, "condt_pretrain": self.condt_pretrain_gain_pct}.get(column)


# Table 7, in the paper's row order. Rows: DT, DT+Prod, ConDT w/o Prod, ConDT, ConDT Pretrain,
# ConDT % Gain, ConDT Pretrain % Gain.
OVERHEAD: dict[str, OverheadRow] = {
    "hopper-medium": OverheadRow(145, 100, 130.15, 164, 231, 13.10, 59.31),
    "halfcheetah-medium": OverheadRow(244.18, 167.8, 201.53, 242.6, 304.55, -0.65, 24.72),
    "walker2d-medium": OverheadRow(163.92, 157.13, 181.13, 216.43, 271, 32.04, 65.33),
    "hopper-medium-replay": OverheadRow(154.82, 214.47, 220.53, 237.9, 277.95, 53.67, 79.54),
    "halfcheetah-medium-replay": OverheadRow(268.33, 288.5, 348.28, 345.69, 374.3, 28.83, 39.49),
    "walker2d-medium-replay": OverheadRow(187.03, 212.1, 243.48, 240, 269.92, 28.32, 44.32),
    "hopper-medium-expert": OverheadRow(181.35, 191.27, 211.15, 206.07, 274.22, 13.63, 51.21),
    "halfcheetah-medium-expert": OverheadRow(255.2, 257.9, 304.68, 306.5, 319.9, 20.10, 25.35),
    "walker2d-medium-expert": OverheadRow(221.22, 219.73, 255.98, 280.05, 306.78, 26.60, 38.68),
    "pong": OverheadRow(372.6, 311.9, 461.83, None, 326, None, -12.51),
    "breakout": OverheadRow(587.68, 565.95, 589.99, 602.21, 615.55, 2.47, 4.74),
    "qbert": OverheadRow(348.7, 306.95, 482.78, None, 326.7, None, -6.31),
    "seaquest": OverheadRow(253.33, 168.98, 318.22, 489.02, 359.92, 93.04, 42.07),
    "pen": OverheadRow(41.62, 41.33, 51.4, 50.82, 76.06, 22.11, 82.76),
    "hammer": OverheadRow(92.61, 66.02, 75.42, 73.13, 97.68, -21.03, 5.48),
    "relocate": OverheadRow(62.45, 64.1, 70.52, 68.62, 67.8, 9.88, 8.57),
}
# Table 7's "Average" row, as printed. Only the ConDT and "ConDT % Gain" entries equal the means
# of their columns (251.65 over 14 rows, 23.01); the others do not (e.g. the DT column's mean is
# 223.75, the "Pretrain % Gain" column's 34.55). The text's "23% and 38% longer" quotes this row.
OVERHEAD_AVERAGE = OverheadRow(260.26, 243.28, 303.83, 251.65, 274.76, 23.01, 38)


# -- lookups -----------------------------------------------------------------------------------
def _check_table(table: str) -> None:
    if table not in TABLE_NAMES:
        raise KeyError(f"unknown table '{table}'; tables: {', '.join(TABLE_NAMES)}")


def table_datasets(table: str) -> tuple[str, ...]:
    """The paper's rows of `table`, in the paper's order."""
    _check_table(table)
    return tuple(OVERHEAD) if table == "overhead" else tuple(TABLES[table])


def table_variants(table: str) -> tuple[str, ...]:
    """The paper's columns of `table` (Table 7: ``condt_pretrain`` is pre-trained ConDT)."""
    _check_table(table)
    if table == "overhead":
        return OVERHEAD_COLUMNS
    return tuple(next(iter(TABLES[table].values())))


def paper_cell(table: str, dataset: str, variant: str) -> PaperCell | None:
    """The paper's number for one cell, or ``None`` where the paper reports none.

    For ``overhead`` (Table 7) the mean is minutes per run and ``se`` is ``None``; an "X" cell is
    ``None``.
    """
    _check_table(table)
    if table == "overhead":
        row = OVERHEAD.get(dataset)
        if row is None or variant not in OVERHEAD_COLUMNS:
            return None
        minutes = row.minutes(variant)
        return None if minutes is None else PaperCell(float(minutes), None)
    return TABLES[table].get(dataset, {}).get(variant)


# -- the paper's claims, as data for the dashboard's verdicts -----------------------------------
@dataclass(frozen=True)
class Claim:
    """A cell claim of Tables 1-3: `better` beats `than` on `dataset`."""

    table: str
    dataset: str
    better: str = "condt"
    than: str = "dt"


@dataclass(frozen=True)
class AverageGainClaim:
    """The abstract: `variant` improves on `than` by `gain_pct` % on average over `table`'s datasets."""

    table: str
    gain_pct: float
    variant: str = "condt"
    than: str = "dt"


def cell_claims(better: str = "condt", than: str = "dt") -> list[Claim]:
    """Every cell of Tables 1-3 where the paper's mean for `better` exceeds that for `than`."""
    out = []
    for table, rows in TABLES.items():
        for dataset, cells in rows.items():
            if better in cells and than in cells and cells[better].mean > cells[than].mean:
                out.append(Claim(table, dataset, better, than))
    return out


# ConDT > DT is reported in all 16 cells (9 gym, 4 Atari, 3 Adroit).
CLAIMS: tuple[Claim, ...] = tuple(cell_claims("condt", "dt"))
AVERAGE_GAIN_CLAIMS: tuple[AverageGainClaim, ...] = (
    AverageGainClaim("gym", 10.0),
    AverageGainClaim("atari", 39.0),
    AverageGainClaim("adroit", 20.0),
)
