"""/api/results/{table}: the paper's tables with ours beside them (JSON, or a CSV / Markdown / LaTeX
file with `format`); the figures' data; datasets."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response

from condt.records import BUDGET_PATTERN
from condt.tables import Score, View
from service import exports, results
from service.api.deps import SessionDep
from service.api.schemas.results import ResultsTable

router = APIRouter(tags=["results"])
Table = Literal["gym", "atari", "adroit", "overhead"]
Format = Literal["json", "csv", "md", "tex"]
Preset = Annotated[Literal["auto", "paper", "reference"], Query(description=(
    "whose runs a cell shows: 'auto' (the chosen budget's preset, the paper's at equal budgets), "
    "'paper' or 'reference' (the authors' code); `preset_comparisons` has both where a cell has both"))]
DatasetFilter = Annotated[str | None, Query(max_length=64, description="only this dataset")]
FILES = {exports.MEDIA_TYPES[f]: {"schema": {"type": "string"}} for f in exports.FORMATS}
EXPORTS = {200: {"description": "The table: JSON, or with `format` a file (Content-Disposition: attachment) "
                 "of one line per cell and a provenance footer", "content": FILES}}


@router.get("/results/{table}", response_model=ResultsTable, responses=EXPORTS,
            summary="Table 1 (gym), 2 (atari), 3 (adroit) or 7 (overhead): ours vs the paper")
def paper_table(table: Table, session: SessionDep,
                view: Annotated[View, Query(description="which evaluation of each seed counts")] = "last",
                score: Annotated[Score, Query(description="raw return or D4RL-normalised score")] = "return",
                sweep_id: Annotated[int | None, Query(ge=1, le=2**31 - 1,
                                                      description="only this sweep's runs")] = None,
                budget: Annotated[str, Query(max_length=64, pattern=BUDGET_PATTERN,
                                             description="'auto' or a key of `budgets`")] = "auto",
                fmt: Annotated[Format, Query(alias="format", description=(
                    "json (the default), or a file: csv (exact numbers), md or tex (rounded), "
                    "one line per cell with its budget and a provenance footer"))] = "json",
                preset: Preset = "auto",
                ) -> dict | Response:
    result = results.results_table(session, table, view, score, sweep_id=sweep_id, budget=budget,
                                   preset=preset)
    if fmt == "json":
        return result
    body, media_type, filename = exports.render(result, fmt, exports.export_provenance(sweep_id))
    return Response(body, media_type=media_type,
                    headers={"Content-Disposition": f"attachment; filename={filename}"})


@router.get("/figures/learning-curves", response_model=list[dict[str, Any]],
            summary="Per dataset, each variant's evaluation over main steps: mean and SE over seeds")
def learning_curves(session: SessionDep, table: Literal["gym", "atari", "adroit"] = "gym",
                    score: Annotated[Score, Query(description="raw return or normalised")] = "return",
                    sweep_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
                    budget: Annotated[str, Query(max_length=64, pattern=BUDGET_PATTERN,
                                                 description="as for the tables")] = "auto",
                    preset: Preset = "auto") -> list[dict]:
    return results.learning_curves(session, table, score, sweep_id=sweep_id, budget=budget,
                                   preset=preset)


@router.get("/figures/probe-curves", response_model=list[dict[str, Any]],
            summary="Per dataset, each variant's state-information probe (held-out state R² from "
                    "the GPT's state tokens) over training steps: mean and SE over seeds")
def probe_curves(session: SessionDep, table: Literal["gym", "atari", "adroit"] = "gym",
                 sweep_id: Annotated[int | None, Query(ge=1, le=2**31 - 1)] = None,
                 budget: Annotated[str, Query(max_length=64, pattern=BUDGET_PATTERN,
                                              description="as for the tables")] = "auto",
                 preset: Preset = "auto") -> list[dict]:
    return results.probe_curves(session, table, sweep_id=sweep_id, budget=budget, preset=preset)


@router.get("/figures/similarity", response_model=list[dict[str, Any]],
            summary="Fig. 3: positive/negative cosine similarity over training, per run")
def similarity(session: SessionDep, dataset: DatasetFilter = None) -> list[dict]:
    return results.similarity_curves(session, dataset)


@router.get("/figures/tsne", response_model=list[dict[str, Any]],
            summary="Fig. 4: t-SNE of state-action embeddings coloured by return bucket, per run")
def tsne(session: SessionDep, dataset: DatasetFilter = None) -> list[dict]:
    return results.tsne_exports(session, dataset)


@router.get("/datasets", response_model=list[dict[str, Any]],
            summary="The 16 registry datasets with availability and provenance")
def datasets() -> list[dict]:
    return results.dataset_choices()
