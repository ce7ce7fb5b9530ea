"""The commits an exported table names: the ones its runs ran at (each run's own MLflow ``git_sha``
tag, an imported run's as its bundle recorded it), counted over exactly the runs in its cells, and
apart from them the commit of the process that exported the file. The API tests put finished runs
into a real app's SQLite database, each with a real MLflow run in the test session's store."""

from __future__ import annotations

import csv
import io

import pytest
from service_testing import TINY, live_client

from condt import mlflow_names as names
from condt import tables
from condt.config import RunConfig, flatten
from condt.records import Budget, RunRecord
from condt.tables.cells import table_commits
from service import exports

RAN_AT = "a1" * 20  # most runs' commit
LATER = "c3" * 20  # one ConDT seed's
SHORT = "d4" * 20  # the run of the shorter budget
ELSEWHERE = "b2" * 20  # the imported run's
EXPORTER = "e5" * 20  # the process that exports the files


def _footer(text: str) -> list[str]:
    return [line[2:] for line in text.splitlines() if line.startswith("# ")]


def _line(lines: list[str], start: str) -> str:
    (line,) = [x for x in lines if x.startswith(start)]
    return line


@pytest.fixture
def exporter(monkeypatch):
    """The exporting process runs at EXPORTER (the runs ran at other commits)."""
    monkeypatch.setattr(exports, "git_sha", lambda: EXPORTER)


# -- the footer, from results of synthetic records --------------------------------------------------
def _result(commits: dict[tuple[str, int], str | None]) -> dict:
    records = [RunRecord("hopper-medium", variant, seed, eval_history=[1000.0 + 10 * seed],
                         budget=Budget("reference", 100, 0, 2), commit=commit)
               for (variant, seed), commit in commits.items()]
    rows = tables.aggregate_table(records, "gym")
    return {"table": "gym", "title": "Table 1", "view": "last", "score": "return", "budget": "auto",
            "rows": rows, "verdicts": [], "sources": {}, "commits": table_commits(rows)}


def test_the_footer_names_the_runs_commit_and_the_exporter_apart(exporter):
    result = _result({("dt", 0): RAN_AT, ("dt", 1): RAN_AT})
    prov = exports.export_provenance()
    assert prov["exporter_commit"] == EXPORTER and "commit" not in prov
    for fmt, comment in (("csv", "# "), ("tex", "% ")):
        text = exports.render(result, fmt, prov)[0].decode()
        lines = [line[len(comment):] for line in text.splitlines() if line.startswith(comment)]
        assert _line(lines, "runs' commits:") == f"runs' commits: {RAN_AT} (2 runs)"
        assert _line(lines, "exported by:").startswith(f"exported by: {EXPORTER} at ")
        assert EXPORTER not in _line(lines, "runs' commits:")
        assert sum(EXPORTER in line for line in lines) == 1
    md = exports.render(result, "md", prov)[0].decode()
    assert f"runs' commits: {RAN_AT} (2 runs).\\" in md and f"exported by: {EXPORTER} at " in md


def test_two_commits_are_listed_with_their_counts_most_runs_first():
    result = _result({("dt", 0): LATER, ("dt", 1): RAN_AT, ("dt", 2): RAN_AT, ("condt", 0): RAN_AT,
                      ("condt", 1): None})
    assert result["commits"] == [{"commit": RAN_AT, "runs": 3}, {"commit": LATER, "runs": 1},
                                 {"commit": None, "runs": 1}]
    lines = _footer(exports.render(result, "csv", {"exporter_commit": EXPORTER})[0].decode())
    assert _line(lines, "runs' commits:") == (
        f"runs' commits: {RAN_AT} (3 runs), {LATER} (1 run), not recorded (1 run)")


def test_without_commit_tags_the_footer_says_they_were_not_recorded():
    for result, text in ((_result({("dt", 0): None, ("dt", 1): None}), "not recorded (2 runs)"),
                         (_result({}), "no runs")):
        lines = _footer(exports.render(result, "csv", {"exporter_commit": EXPORTER})[0].decode())
        assert _line(lines, "runs' commits:") == f"runs' commits: {text}"


# -- the API, over finished runs with real MLflow runs ---------------------------------------------
def _config(variant: str, seed: int, steps: int) -> dict:
    from condt.data.registry import DatasetFacts
    from condt.experiment import resolve_config

    cfg = RunConfig(dataset="hopper-medium", variant=variant, seed=seed, fidelity="reference")
    cfg = cfg.with_overrides({**flatten(TINY), "train.steps": steps})
    facts = DatasetFacts("hopper-medium", 4000, 200, "generated:test-rollouts")
    return resolve_config(cfg, facts).model_dump(mode="json")


def _mlflow_run(commit: str | None) -> str:
    """A finished MLflow run tagged with the commit it ran at (``unknown`` where git gave none)."""
    from condt import tracking

    c = tracking.client()
    run_id = c.create_run(tracking.experiment_id(c),
                          tags={names.GIT_SHA: commit or "unknown"}).info.run_id
    c.set_terminated(run_id, "FINISHED")
    return run_id


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    """Sweep 1: DT and ConDT seeds 0-2 at 60 steps (five at RAN_AT, ConDT seed 2 at LATER) and a
    ConDT seed at 30 steps (SHORT). Sweep 2: a DT seed whose run has no commit and a ConDT seed
    imported from a bundle (ELSEWHERE), both at 60 steps."""
    from service.models import Run, Sweep, utcnow

    with live_client(tmp_path_factory.mktemp("export-commits") / "service.db", scheduler=False) as client:
        with client.app.state.db.sessions() as session:
            sweeps = [Sweep(name=n, fidelity="reference", variants=["dt", "condt"],
                            datasets=["hopper-medium"], seeds=[0, 1, 2, 3], config={}) for n in "ab"]
            session.add_all(sweeps)
            session.flush()
            runs = [(0, "dt", s, 60, RAN_AT, None) for s in range(3)]
            runs += [(0, "condt", 0, 60, RAN_AT, None), (0, "condt", 1, 60, RAN_AT, None),
                     (0, "condt", 2, 60, LATER, None), (0, "condt", 0, 30, SHORT, None),
                     (1, "dt", 3, 60, None, None), (1, "condt", 3, 60, None, ELSEWHERE)]
            for sweep, variant, seed, steps, commit, imported in runs:
                cfg = _config(variant, seed, steps)
                session.add(Run(
                    sweep_id=sweeps[sweep].id, variant=variant, dataset="hopper-medium", seed=seed,
                    status="succeeded", config=cfg, resolved_config=cfg, total_steps=steps,
                    step=steps, checkpoint_dir="" if imported else f"/nonexistent/{variant}-{seed}",
                    mlflow_run_id=None if imported else _mlflow_run(commit),
                    origin={"bundle": "far away", "commit": imported} if imported else None,
                    eval_history=[800.0 + 50 * (variant == "condt") + seed] * 3,
                    dataset_source="generated:test-rollouts", total_seconds=30.0 + seed,
                    finished_at=utcnow()))
            session.commit()
            client.sweep_ids = [s.id for s in sweeps]
        yield client


def _csv(api, query: str) -> tuple[list[dict], list[str]]:
    text = api.get(f"/api/results/gym?format=csv&{query}").text
    body = [line for line in text.splitlines() if not line.startswith("# ")]
    return list(csv.DictReader(io.StringIO("\n".join(body) + "\n"))), _footer(text)


def _cell(rows: list[dict], variant: str) -> dict:
    return next(r for r in rows if (r["dataset"], r["variant"]) == ("hopper-medium", variant))


def test_an_exported_table_names_its_runs_commits_not_the_exporters(api, exporter):
    data = api.get("/api/results/gym").json()
    assert data["commits"] == [{"commit": RAN_AT, "runs": 5}, {"commit": ELSEWHERE, "runs": 1},
                               {"commit": LATER, "runs": 1}, {"commit": None, "runs": 1}]
    assert _cell(data["rows"], "condt")["commits"] == [
        {"commit": RAN_AT, "runs": 2}, {"commit": ELSEWHERE, "runs": 1}, {"commit": LATER, "runs": 1}]
    rows, footer = _csv(api, "")
    assert _line(footer, "runs' commits:") == (f"runs' commits: {RAN_AT} (5 runs), {ELSEWHERE} (1 run), "
                                               f"{LATER} (1 run), not recorded (1 run)")
    assert _line(footer, "exported by:").startswith(f"exported by: {EXPORTER} at ")
    assert sum(EXPORTER in line for line in footer) == 1  # the exporter is named once, as the exporter
    assert _cell(rows, "dt")["commits"] == f"{RAN_AT}=3; unrecorded=1"
    assert _cell(rows, "condt")["commits"] == f"{RAN_AT}=2; {ELSEWHERE}=1; {LATER}=1"
    for fmt, comment in (("md", ""), ("tex", "% ")):
        text = api.get(f"/api/results/gym?format={fmt}").text
        assert f"{comment}runs' commits: {RAN_AT} (5 runs)" in text and EXPORTER in text
        assert SHORT not in text  # its run is in no cell of this selection


def test_the_commits_follow_the_sweep_budget_and_preset_the_table_used(api, exporter):
    first, second = api.sweep_ids
    _, footer = _csv(api, f"sweep_id={first}")
    assert _line(footer, "runs' commits:") == f"runs' commits: {RAN_AT} (5 runs), {LATER} (1 run)"
    _, footer = _csv(api, f"sweep_id={second}")
    assert _line(footer, "runs' commits:") == f"runs' commits: {ELSEWHERE} (1 run), not recorded (1 run)"
    _, footer = _csv(api, "budget=reference/30/2")
    assert _line(footer, "runs' commits:") == f"runs' commits: {SHORT} (1 run)"
    _, footer = _csv(api, "preset=paper")  # no run of the paper's preset: no cell has runs
    assert _line(footer, "runs' commits:") == "runs' commits: no runs"
    assert api.get(f"/api/results/gym?sweep_id={second}").json()["commits"] == [
        {"commit": ELSEWHERE, "runs": 1}, {"commit": None, "runs": 1}]
