"""Exports of the paper's tables (CSV, Markdown, LaTeX): each file, parsed back, gives the numbers of
the API's JSON rows (CSV exactly, Markdown and LaTeX to their 3 significant digits), in the rows'
order, and ends with its provenance. Unit tests render `condt.tables` aggregates of synthetic run
records; the API tests read finished runs put straight into a real app's SQLite database."""

from __future__ import annotations

import csv
import html
import io
import math
import re
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from service_testing import TINY, live_client

from condt import paper, tables
from condt.config import VARIANT_LABELS, RunConfig, flatten
from condt.records import Budget, RunRecord
from condt.tables.cells import table_commits
from condt.tracking import git_sha
from service import exports
from service.jsonsafe import clean

PROV = {"exporter_commit": "0123abcd", "exported_at": "2026-01-02T03:04:05Z", "sweep_id": None}
NAMES = {**VARIANT_LABELS, **paper.OVERHEAD_LABELS}
SOURCE = "generated:test_rollouts#1 & more"  # LaTeX specials: escaped in .tex, verbatim elsewhere
NUMBERS = ("mean", "se", "p_vs_dt", "paper_mean", "paper_se", "gain_pct", "paper_gain_pct")


# -- results_table-shaped input from synthetic records --------------------------------------------
def _budget(steps: int, pretrain: int = 0, episodes: int = 2) -> Budget:
    return Budget("reference", steps, pretrain, episodes)


def _records() -> list[RunRecord]:
    rng = np.random.default_rng(7)
    out = []
    for variant, base, pretrain in (("dt", 1500.0, 0), ("condt", 1650.0, 200), ("dt_prod", 1480.0, 0)):
        for seed in range(3):
            history = list(base + rng.normal(0, 80, size=3))
            out.append(RunRecord("hopper-medium", variant, seed, eval_history=history, dataset_source=SOURCE,
                                 total_seconds=600.0 + 90 * (variant != "dt") + rng.normal(0, 5),
                                 pretrain_steps=pretrain, budget=_budget(1000, pretrain),
                                 commit="c0ffee12" if seed < 2 else "deadbeef"))
    # one seed: no SE; a second, shorter budget of DT beside the first
    out.append(RunRecord("walker2d-medium", "condt", 0, eval_history=[-3.21987654],
                         dataset_source="generated:walker", total_seconds=61.0, budget=_budget(500)))
    out.append(RunRecord("hopper-medium", "dt", 5, eval_history=[0.0123456789], dataset_source=SOURCE,
                         total_seconds=5.0, budget=_budget(100)))
    return out


def _result(table: str, view: str = "last", score: str = "return", budget: str = "auto") -> dict:
    """What `service.results.results_table` returns for these records."""
    records = _records()
    rows = tables.aggregate_table(records, table, view, score, tables.parse_selector(budget))
    sources: dict[str, set[str]] = {}
    for row in rows:
        sources.setdefault(row["dataset"], set()).update(row["sources"])
    return clean({"table": table, "title": paper.TABLE_TITLES[table], "view": view, "score": score,
                  "budget": budget, "budgets": tables.table_budgets(records, table), "rows": rows,
                  "verdicts": tables.verdicts(rows), "commits": table_commits(rows),
                  "sources": {d: sorted(s) for d, s in sources.items() if s}})


# -- parsing the files back -----------------------------------------------------------------------
def _body_and_footer(text: str, comment: str) -> tuple[list[str], list[str]]:
    lines = text.splitlines()
    footer = [line[len(comment):] for line in lines if line.startswith(comment)]
    return [line for line in lines if not line.startswith(comment)], footer


def parse_csv(text: str) -> tuple[list[dict], list[str]]:
    body, footer = _body_and_footer(text, "# ")
    return list(csv.DictReader(io.StringIO("\n".join(body) + "\n"))), footer


def _cells(line: str, sep: str) -> list[str]:
    return [c.strip() for c in re.split(rf"(?<!\\){re.escape(sep)}", line)]


def parse_md(text: str) -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows of cells, verdict lines) of the export's pipe table."""
    table = [line for line in text.splitlines() if line.startswith("| ")]
    header, rows = table[0], table[1:]
    verdicts = [line[2:] for line in text.splitlines() if line.startswith("- ")]
    return _cells(header.strip()[1:-1], "|"), [_cells(r.strip()[1:-1], "|") for r in rows], verdicts


def parse_tex(text: str) -> tuple[list[str], list[list[str]]]:
    lines = text.splitlines()
    top, mid, bottom = lines.index(r"\toprule"), lines.index(r"\midrule"), lines.index(r"\bottomrule")
    row = re.compile(r"^(?P<cells>.*) \\\\$")
    header = _cells(row.match(lines[top + 1])["cells"], "&")
    return header, [_cells(row.match(line)["cells"], "&") for line in lines[mid + 1:bottom]]


TEX_VALUE = r"(-?[\d.]+)(?: \\times 10\^\{(-?\d+)\})?"  # 12.3 or 3.86 \times 10^{-5}
TEX_NUMBER = re.compile(rf"^\${TEX_VALUE}(?: \\pm {TEX_VALUE})?\$$")


def _tex_pair(cell: str) -> tuple[float | None, float | None]:
    """`$mean \\pm se$`, `$mean$` or `--` back to numbers."""
    if cell == "--":
        return None, None
    m = TEX_NUMBER.match(cell)
    assert m, f"not a LaTeX number cell: {cell!r}"
    mean = float(f"{m[1]}e{m[2] or 0}")
    return mean, (None if m[3] is None else float(f"{m[3]}e{m[4] or 0}"))


def _readable(cell: str) -> float | None:
    """A Markdown / LaTeX number back: '–' / '--' is None; thousands separators and % go."""
    if cell in ("–", "--"):
        return None
    return float(cell.replace(",", "").replace("~\\%", "").replace(" %", "").strip("$"))


def assert_rounded(parsed: float | None, exact: float | None, what: str) -> None:
    """`parsed` is `exact` to 3 significant digits (integers from 1000 up)."""
    if exact is None:
        assert parsed is None, f"{what}: {parsed} where the JSON has none"
        return
    assert parsed is not None, f"{what}: no value where the JSON has {exact}"
    assert math.isclose(parsed, exact, rel_tol=0.005, abs_tol=1e-12), f"{what}: {parsed} vs {exact}"


def _unescape_tex(text: str) -> str:
    return re.sub(r"\\([&%$#_{}])", r"\1", text)


# -- checks against the JSON rows -----------------------------------------------------------------
def check_csv(text: str, result: dict) -> list[str]:
    rows, footer = parse_csv(text)
    assert rows and list(rows[0]) == [key for key, _, _ in exports.csv_columns(result["table"])]
    assert len(rows) == len(result["rows"])
    for got, want in zip(rows, result["rows"], strict=True):
        assert (got["dataset"], got["variant"]) == (want["dataset"], want["variant"])
        for key in NUMBERS:
            if key in got:
                value = None if got[key] == "" else float(got[key])
                assert value == want.get(key), (want["dataset"], want["variant"], key, got[key])
        assert int(got["n"]) == want["n"]
        budget = want["budget"] or {}
        for key in ("steps", "pretrain_steps", "eval_episodes"):
            assert (int(got[key]) if got[key] else None) == budget.get(key)
        assert (float(got["fraction"]) if got["fraction"] else None) == budget.get("fraction")
        assert (got["fidelity"] or None) == budget.get("fidelity")
        assert (got["sources"].split("; ") if got["sources"] else []) == want["sources"]
        assert got["commits"] == "; ".join(f"{c['commit'] or 'unrecorded'}={c['runs']}"
                                           for c in want["commits"])
    return footer


def check_md(text: str, result: dict) -> None:
    header, rows, verdicts = parse_md(text)
    col = {name: i for i, name in enumerate(header)}
    assert len(rows) == len(result["rows"])
    for cells, want in zip(rows, result["rows"], strict=True):
        what = f"{want['dataset']} {want['variant']}"
        assert cells[col["Dataset"]] == want["dataset"] and cells[col["Variant"]] == NAMES[want["variant"]]
        for key, head in (("mean", "Ours"), ("se", "SE"), ("p_vs_dt", "p vs DT"), ("paper_mean", "Paper"),
                          ("paper_se", "Paper SE"), ("gain_pct", "% over DT"),
                          ("paper_gain_pct", "Paper % over DT")):
            if head in col:
                assert_rounded(_readable(cells[col[head]]), want.get(key), f"{what} {key}")
        assert _readable(cells[col["n"]]) == want["n"]
        check_budget(cells, col, want, what)
        sources = cells[col["Data sources"]]
        assert (sources.split("; ") if sources != "–" else []) == want["sources"]
    assert verdicts == [v["text"] for v in result["verdicts"]]


def check_budget(cells: list[str], col: dict[str, int], want: dict, what: str) -> None:
    """A rendered row's budget columns (md and tex) against the API row's budget."""
    budget = want["budget"] or {}
    for key, head in (("steps", "Main steps"), ("pretrain_steps", "Pre-training steps"),
                      ("eval_episodes", "Eval episodes")):
        assert _readable(cells[col[head]]) == budget.get(key), f"{what} {key}"
    share = _readable(cells[col["Share of the paper's steps"]])
    assert_rounded(None if share is None else share / 100, budget.get("fraction"), f"{what} fraction")


def check_tex(text: str, result: dict) -> None:
    header, rows = parse_tex(text)
    col = {name: i for i, name in enumerate(header)}
    assert len(rows) == len(result["rows"])
    for cells, want in zip(rows, result["rows"], strict=True):
        what = f"{want['dataset']} {want['variant']}"
        assert len(cells) == len(header), cells
        assert cells[col["Dataset"]] == want["dataset"] and cells[col["Variant"]] == NAMES[want["variant"]]
        for key_mean, key_se, head in (("mean", "se", "Ours"), ("paper_mean", "paper_se", "Paper")):
            mean, se = _tex_pair(cells[col[head]])
            assert_rounded(mean, want[key_mean], f"{what} {key_mean}")
            assert_rounded(se, want[key_se] if want[key_mean] is not None else None, f"{what} {key_se}")
        assert_rounded(_tex_pair(cells[col["$p$ vs DT"]])[0], want["p_vs_dt"], f"{what} p")
        if result["table"] == "overhead":
            assert_rounded(_tex_pair(cells[col[r"\% over DT"]])[0], want["gain_pct"], f"{what} gain")
            assert_rounded(_tex_pair(cells[col[r"Paper \% over DT"]])[0], want["paper_gain_pct"],
                           f"{what} paper gain")
        assert _readable(cells[col["$n$"]]) == want["n"]
        check_budget(cells, col, want, what)
        sources = cells[col["Data sources"]]
        assert ([_unescape_tex(s) for s in sources.split("; ")] if sources != "--" else []) == want["sources"]


def check_footer(lines: list[str], result: dict, exporter: str) -> datetime:
    """The provenance lines: title, selection, the runs' commits, every dataset's sources, the
    exporter's commit and the UTC time."""
    text = "\n".join(lines)
    assert f"ConDT Lab export: {result['title']}" in lines[0]
    assert f"view = {result['view']}" in text and f"score = {result['score']}" in text
    assert f"budget = {result['budget']}" in text
    assert f"runs' commits: {exports.commits_text(result['commits'])}" in lines
    for dataset, names in result["sources"].items():
        assert f"sources of {dataset}: {', '.join(names)}" in lines
    stamp = re.search(rf"exported by: {re.escape(exporter)} at (\S+) \(UTC\)", text)
    assert stamp, text
    return datetime.strptime(stamp[1], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc)


# -- unit tests of `service.exports.render` -------------------------------------------------------
@pytest.mark.parametrize("table", ["gym", "overhead"])
def test_csv_parses_back_to_the_rows_exactly_with_a_provenance_footer(table):
    result = _result(table)
    body, media_type, name = exports.render(result, "csv", PROV)
    assert media_type == "text/csv" and name == f"condt-{table}-last-return.csv"
    footer = check_csv(body.decode(), result)
    check_footer(footer, result, PROV["exporter_commit"])
    assert "exported by: 0123abcd at 2026-01-02T03:04:05Z (UTC)" in footer
    assert any(r["n"] >= 2 and r["se"] is not None for r in result["rows"])  # real SEs were compared
    assert any(r["n"] == 1 and r["se"] is None for r in result["rows"])  # and a cell without one


@pytest.mark.parametrize("table", ["gym", "overhead"])
def test_markdown_gives_the_rows_to_3_significant_digits_and_the_verdicts(table):
    result = _result(table, view="avg_last_3")
    body, media_type, name = exports.render(result, "md", PROV)
    assert media_type == "text/markdown" and name == f"condt-{table}-avg_last_3-return.md"
    text = body.decode()
    check_md(text, result)
    assert text.startswith(f"## {result['title']}\n")
    footer = text.rstrip("\n").split("\n\n")[-1]  # the last paragraph
    lines = [line.rstrip("\\").strip("*").rstrip(".").replace("\\|", "|") for line in footer.splitlines()]
    check_footer(lines, result, PROV["exporter_commit"])
    if table == "gym":
        assert any("hopper-medium" in v for v in parse_md(text)[2])


@pytest.mark.parametrize("table", ["gym", "overhead"])
def test_latex_is_a_booktabs_tabular_of_mean_pm_se_cells_with_comment_provenance(table):
    result = _result(table, score="normalized" if table == "gym" else "return")
    body, media_type, name = exports.render(result, "tex", PROV)
    assert media_type == "text/x-tex" and name.endswith(".tex")
    text = body.decode()
    assert "\\begin{tabular}{" in text and text.rstrip().splitlines()[-1].startswith("%")
    check_tex(text, result)
    assert r"generated:test\_rollouts\#1 \& more" in text  # escaped in the table
    footer = [line[2:] for line in text.splitlines() if line.startswith("% ")]
    check_footer(footer, result, PROV["exporter_commit"])  # comments stay verbatim


def test_the_budget_selection_and_the_sweep_appear_in_the_footer():
    result = _result("gym", budget="reference/100/2")
    dt = next(r for r in result["rows"] if (r["dataset"], r["variant"]) == ("hopper-medium", "dt"))
    assert dt["n"] == 1 and dt["budget"]["steps"] == 100  # the selection changed the cells
    body, _, _ = exports.render(result, "csv", {**PROV, "sweep_id": 4})
    footer = check_csv(body.decode(), result)
    assert any("budget = reference/100/2 (100 main steps, 2 eval episodes (reference))" in line
               and "runs = sweep 4 only" in line for line in footer)


def test_rounding_and_escaping():
    cases = {2097.4: "2097", 38.94: "38.9", 13.64: "13.6", 0.07123: "0.0712", 9.996: "10.0",
             -1.234: "-1.23", 0.0: "0", 999.7: "1000", 1.5e-7: "1.50e-07", 123456.0: "123456",
             0.07: "0.07", -0.65: "-0.65", 1.0: "1.00", 44.0: "44.0", 0.0100: "0.01"}
    assert {v: exports.rounded(v) for v in cases} == cases
    assert exports.rounded(None) is None and exports.rounded(float("nan")) is None
    assert exports.tex_escape(r"a_b & 50% #1 {x} $ ~ ^ \ ") == (
        r"a\_b \& 50\% \#1 \{x\} \$ \textasciitilde{} \textasciicircum{} \textbackslash{} ")


def test_an_unknown_format_is_refused_naming_the_formats():
    with pytest.raises(ValueError, match="unknown export format 'xlsx'; formats: csv, md, tex"):
        exports.render(_result("gym"), "xlsx", PROV)


# -- the API, over finished runs in a real app's database -----------------------------------------
def _config(variant: str, seed: int, steps: int) -> dict:
    from condt.data.registry import DatasetFacts
    from condt.experiment import resolve_config

    cfg = RunConfig(dataset="hopper-medium", variant=variant, seed=seed, fidelity="reference")
    cfg = cfg.with_overrides({**flatten(TINY), "train.steps": steps})
    facts = DatasetFacts("hopper-medium", 4000, 200, "generated:test-rollouts")
    return resolve_config(cfg, facts).model_dump(mode="json")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    from service.models import Run, Sweep, utcnow

    with live_client(tmp_path_factory.mktemp("exports") / "service.db", scheduler=False) as client:
        rng = np.random.default_rng(3)
        with client.app.state.db.sessions() as session:
            sweep = Sweep(name="exports", fidelity="reference", variants=["dt", "condt"],
                          datasets=["hopper-medium"], seeds=[0, 1, 2], config={})
            session.add(sweep)
            session.flush()
            for variant, base, steps in (("dt", 800.0, 60), ("condt", 900.0, 60), ("condt", 700.0, 30)):
                for seed in range(3 if steps == 60 else 1):
                    cfg = _config(variant, seed, steps)
                    history = [float(v) for v in base + rng.normal(0, 40, size=3)]
                    session.add(Run(
                        sweep_id=sweep.id, variant=variant, dataset="hopper-medium", seed=seed,
                        status="succeeded", config=cfg, resolved_config=cfg, total_steps=steps + 20,
                        step=steps + 20, checkpoint_dir=f"/nonexistent/{variant}-{seed}",
                        eval_history=history, dataset_source="generated:test-rollouts",
                        total_seconds=float(30 + 10 * (variant != "dt") + rng.normal(0, 1)),
                        finished_at=utcnow()))
            session.commit()
            client.sweep_id = sweep.id
        yield client


@pytest.mark.parametrize("table,query", [("gym", "view=best&score=normalized"), ("gym", ""),
                                         ("overhead", "budget=reference/60/2")])
def test_the_api_files_give_the_numbers_of_its_json(api, table, query):
    data = api.get(f"/api/results/{table}?{query}").json()
    assert any(r["n"] == 3 for r in data["rows"]) and data["sources"] == {
        "hopper-medium": ["generated:test-rollouts"]}
    checks = {"csv": check_csv, "md": check_md, "tex": check_tex}
    types = {"csv": "text/csv", "md": "text/markdown", "tex": "text/x-tex"}
    for fmt, check in checks.items():
        before = datetime.now(timezone.utc).replace(microsecond=0)
        response = api.get(f"/api/results/{table}?{query}&format={fmt}")
        assert response.status_code == 200, response.text
        assert response.headers["content-type"] == f"{types[fmt]}; charset=utf-8"
        assert response.headers["content-disposition"] == (
            f"attachment; filename=condt-{table}-{data['view']}-{data['score']}.{fmt}")
        check(response.text, data)
        if fmt == "csv":
            stamp = check_footer(parse_csv(response.text)[1], data, git_sha())
            assert before <= stamp <= datetime.now(timezone.utc) + timedelta(seconds=1)


def test_the_api_json_stays_the_default_and_the_sweep_filter_reaches_the_footer(api):
    assert api.get("/api/results/gym").json() == api.get("/api/results/gym?format=json").json()
    text = api.get(f"/api/results/gym?format=csv&sweep_id={api.sweep_id}").text
    assert f"runs = sweep {api.sweep_id} only" in text


def test_the_api_refuses_an_unknown_format_with_422_naming_the_formats(api):
    response = api.get("/api/results/gym?format=xlsx")
    assert response.status_code == 422
    (error,) = response.json()["detail"]
    assert error["loc"] == ["query", "format"]
    assert all(f"'{f}'" in error["msg"] for f in ("json", "csv", "md", "tex")), error["msg"]


def test_the_openapi_schema_declares_the_file_media_types(api):
    op = api.get("/openapi.json").json()["paths"]["/api/results/{table}"]["get"]
    assert set(op["responses"]["200"]["content"]) == {"application/json", "text/csv", "text/markdown",
                                                       "text/x-tex"}
    assert any(p["name"] == "format" and p["in"] == "query" for p in op["parameters"])


def test_the_dashboards_download_links_fetch_the_pages_selection(api):
    """`_export_links.html` with the context results_page and overhead_page give their templates."""
    from dashboard.routes import templates

    template = templates.env.get_template("_export_links.html")
    gym = api.get("/api/results/gym?view=best&score=normalized&budget=reference/60/2").json()
    overhead = api.get("/api/results/overhead?budget=reference/60/2").json()
    pages = [(template.render(result=gym, table="gym", view="best", score="normalized",
                              budget="reference/60/2"), "condt-gym-best-normalized"),
             (template.render(result=overhead, budget="reference/60/2"), "condt-overhead-last-return")]
    for rendered, stem in pages:
        links = dict(zip(re.findall(r">(CSV|Markdown|LaTeX)</a>", rendered),
                         (html.unescape(h) for h in re.findall(r'href="([^"]+)"', rendered)), strict=True))
        assert set(links) == {"CSV", "Markdown", "LaTeX"}
        for label, ext in (("CSV", "csv"), ("Markdown", "md"), ("LaTeX", "tex")):
            assert f"format={ext}" in links[label] and "budget=reference/60/2" in links[label]
            response = api.get(links[label])
            assert response.status_code == 200, (links[label], response.text)
            assert response.headers["content-disposition"] == f"attachment; filename={stem}.{ext}"
            assert "budget = reference/60/2" in response.text
