"""What /api/results answers: a paper table with ours beside it."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class BudgetChoice(BaseModel):
    key: str = Field(description="fidelity/main steps/eval episodes, or 'unknown'")
    runs: int
    label: str


class ResultsTable(BaseModel):
    table: str
    title: str
    view: str
    score: str
    budget: str = Field(description="'auto' (each cell: its largest budget with 2+ seeds) or a key")
    budgets: list[BudgetChoice] = Field(description="the main budgets the table's runs have")
    preset: str = Field("auto", description="whose runs the cells show: auto, paper or reference")
    rows: list[dict[str, Any]] = Field(description="one per cell, each with its `budget`, its "
                                       "`fidelity` and its `state_information` (the probe)")
    verdicts: list[dict[str, Any]]
    preset_comparisons: list[dict[str, Any]] = Field(
        default_factory=list, description="cells with runs of both presets at one budget: each "
        "preset's mean, SE and n, their difference (paper - reference) and a Welch verdict")
    sources: dict[str, list[str]]
    commits: list[dict[str, Any]] = Field(
        default_factory=list, description="the commits the cells' runs ran at (their MLflow git_sha "
        "tags), each {commit, runs}, most runs first; commit null: runs without one recorded")
