"""The paper's tables as files: CSV (exact numbers), Markdown and LaTeX (rounded), for
``GET /api/results/{table}?format=csv|md|tex``.

`render` takes what `service.results.results_table` returns and writes one line per cell, in the
rows' order: dataset, variant, our mean, SE, n, p vs DT, the paper's mean and SE (Table 7 adds our
and the paper's % over DT), then the cell's budget (main steps, pre-training steps, evaluation
episodes, fraction of the paper's protocol, fidelity), the dataset sources of its runs and how
many of them were imported from results bundles (and which); the CSV adds, before the last, the
commits the cell's runs ran at. Every file ends with its provenance: the table, the view / score /
budget selection, the commits the runs ran at (each run's own MLflow ``git_sha`` tag, with its
count of runs), each dataset's sources, and, apart from those, the commit that exported the file
and the UTC time.

No numbers are computed here: every mean, SE, p-value and verdict arrives from `condt.tables`.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from typing import Any

from condt import paper
from condt.config import VARIANT_LABELS
from condt.tracking import git_sha

FORMATS: tuple[str, ...] = ("csv", "md", "tex")
MEDIA_TYPES: dict[str, str] = {"csv": "text/csv", "md": "text/markdown", "tex": "text/x-tex"}
VARIANT_NAMES = {**VARIANT_LABELS, **paper.OVERHEAD_LABELS}
VIEW_TEXT = {"last": "each seed's last evaluation", "best": "each seed's best evaluation",
             "avg_last_3": "the mean of each seed's last 3 evaluations"}
SCORE_TEXT = {"return": "raw return", "normalized": "D4RL-normalised score (x100)"}
EMPTY = {"md": "–", "tex": "--"}
TEXT_COLUMNS = ("dataset", "variant", "fidelity", "sources", "imported")  # left-aligned in Markdown

Row = Mapping[str, Any]


# -- the columns ----------------------------------------------------------------------------------
def _budget(field: str) -> Callable[[Row], Any]:
    return lambda row: (row.get("budget") or {}).get(field)


def _state(field: str) -> Callable[[Row], Any]:
    """The cell's state-information probe (mean over seeds of the held-out state R²)."""
    return lambda row: (row.get("state_information") or {}).get(field)


def _get(key: str) -> Callable[[Row], Any]:
    return lambda row: row.get(key)


# (CSV header, what the value is, readable header): one line per cell, in this order
_HEAD = [("dataset", _get("dataset"), "Dataset"), ("variant", _get("variant"), "Variant"),
         ("mean", _get("mean"), "Ours"), ("se", _get("se"), "SE"), ("n", _get("n"), "n"),
         ("p_vs_dt", _get("p_vs_dt"), "p vs DT"), ("paper_mean", _get("paper_mean"), "Paper"),
         ("paper_se", _get("paper_se"), "Paper SE")]
_GAINS = [("gain_pct", _get("gain_pct"), "% over DT"),
          ("paper_gain_pct", _get("paper_gain_pct"), "Paper % over DT")]
_TAIL = [("steps", _budget("steps"), "Main steps"),
         ("pretrain_steps", _budget("pretrain_steps"), "Pre-training steps"),
         ("eval_episodes", _budget("eval_episodes"), "Eval episodes"),
         ("fraction", _budget("fraction"), "Share of the paper's steps"),
         ("fidelity", _budget("fidelity"), "Fidelity"),
         ("target_return", lambda row: "; ".join(f"{t:g}" for t in row.get("target_returns") or []),
          "Target return"),
         ("state_r2_initial", _state("initial"), "State R² at init"),
         ("state_r2_after_pretrain", _state("after_pretrain"), "State R² after pre-training"),
         ("state_r2_last", _state("last"), "State R² last"),
         ("sources", lambda row: "; ".join(row.get("sources") or []), "Data sources"),
         ("imported", lambda row: _imported(row.get("imported")), "Imported runs")]
# the CSV's, before "imported": the cell's runs' commits, ``<sha>=<runs>; ...`` (``unrecorded=<runs>``)
_COMMITS = ("commits", lambda row: "; ".join(f"{c.get('commit') or 'unrecorded'}={c.get('runs')}"
                                             for c in row.get("commits") or []), "Commits")


def _imported(info: Mapping[str, Any] | None) -> str:
    """'2 of 3 from bundle-a; bundle-b': the cell's runs that came in results bundles."""
    if not info:
        return ""
    return f"{info['n']} of {info['of']} from " + "; ".join(info.get("bundles") or [])


def columns(table: str) -> list[tuple[str, Callable[[Row], Any], str]]:
    """The columns of a table's export (Table 7, "overhead", has the % over DT too); the CSV's
    add the cells' commits (`csv_columns`)."""
    return _HEAD + (_GAINS if table == "overhead" else []) + _TAIL


def csv_columns(table: str) -> list[tuple[str, Callable[[Row], Any], str]]:
    """The CSV's: `columns` with each cell's runs' commits and their counts before "imported"."""
    cols = columns(table)
    return cols[:-1] + [_COMMITS] + cols[-1:]


# -- numbers --------------------------------------------------------------------------------------
def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def rounded(value: Any, digits: int = 3) -> str | None:
    """`value` to `digits` significant digits (integers from 10**digits up, scientific below 1e-4),
    None for no number: 2097, 38.9, 13.6, 1.00, 0.0712, 0.07, 3.86e-05."""
    if not _finite(value):
        return None
    if value == 0:
        return "0"
    if abs(value) >= 10 ** digits:
        return f"{value:.0f}"
    if abs(value) < 1e-4:
        return f"{value:.{digits - 1}e}"
    v = float(f"{value:.{digits}g}")  # rounded first, so 9.996 becomes 10.0, not 10.00
    if abs(v) >= 10 ** digits:
        return f"{v:.0f}"
    decimals = max(0, digits - 1 - math.floor(math.log10(abs(v))))
    text = f"{v:.{decimals}f}"
    # below 1 no trailing zeros (the paper's 0.07 stays 0.07); from 1 up fixed decimals: 44.0, 1.00
    return text.rstrip("0").rstrip(".") if abs(v) < 1 else text


def _exact(value: Any) -> str:
    """A CSV field: floats as their repr (they parse back equal), empty for None."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _readable(key: str, value: Any) -> str | None:
    """A Markdown / LaTeX cell's text: counts with thousands separators, the fraction as a
    percentage, other numbers to 3 significant digits; None for no value."""
    if value is None or value == "":
        return None
    if key in ("n", "steps", "pretrain_steps", "eval_episodes") and _finite(value):
        return f"{int(value):,}"
    if key == "fraction":
        pct = rounded(100.0 * value) if _finite(value) else None
        return None if pct is None else f"{pct} %"
    if key == "variant":
        return VARIANT_NAMES.get(str(value), str(value))
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return rounded(value)
    return str(value)


# -- provenance -----------------------------------------------------------------------------------
def export_provenance(sweep_id: int | None = None, now: datetime | None = None) -> dict[str, Any]:
    """What an export says about the export itself: the commit of the process exporting it (not
    the runs': those are the result's ``commits``), the time (UTC), the runs used."""
    moment = (now or datetime.now(timezone.utc)).astimezone(timezone.utc)
    return {"exporter_commit": git_sha(), "exported_at": moment.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "sweep_id": sweep_id}


def commits_text(commits: list[Mapping[str, Any]] | None) -> str:
    """'abc (12 runs), def (3 runs), not recorded (1 run)' from a result's ``commits``; 'not
    recorded' where no run has a commit tag, 'no runs' without runs."""
    def runs(n: int) -> str:
        return f"{n} run{'' if n == 1 else 's'}"

    commits = [c for c in commits or [] if c.get("runs")]
    if not commits:
        return "no runs"
    known = [f"{c['commit']} ({runs(c['runs'])})" for c in commits if c.get("commit")]
    missing = sum(int(c["runs"]) for c in commits if not c.get("commit"))
    if not known:
        return f"not recorded ({runs(missing)})"
    return ", ".join(known + ([f"not recorded ({runs(missing)})"] if missing else []))


def _budget_text(result: Mapping[str, Any]) -> str:
    budget = result.get("budget") or "auto"
    if budget == "auto":
        return "auto (each cell: its largest budget with 2+ seeds)"
    labels = {b.get("key"): b.get("label") for b in result.get("budgets") or []}
    return f"{budget} ({labels[budget]})" if labels.get(budget) else budget


def footer_lines(result: Mapping[str, Any], prov: Mapping[str, Any]) -> list[str]:
    """The provenance footer as plain lines (each format marks them as its comments)."""
    view, score = result.get("view") or "last", result.get("score") or "return"
    sweep = prov.get("sweep_id")
    lines = [f"ConDT Lab export: {result.get('title') or result.get('table')}",
             f"selection: view = {view} ({VIEW_TEXT.get(view, view)}); "
             f"score = {score} ({SCORE_TEXT.get(score, score)}); budget = {_budget_text(result)}; "
             f"preset = {result.get('preset') or 'auto'}; "
             f"runs = {f'sweep {sweep} only' if sweep is not None else 'all finished runs'}"]
    budgets = result.get("budgets") or []
    if budgets:
        lines.append("budgets in these runs: " + "; ".join(
            f"{b.get('key')} = {b.get('label')} ({b.get('runs')} run{'' if b.get('runs') == 1 else 's'})"
            for b in budgets))
    for c in result.get("preset_comparisons") or []:
        pairs = (("paper", c["paper"]["mean"]), ("ref", c["reference"]["mean"]), ("diff", c["diff"]),
                 ("se", c["diff_se"]), ("p", c["p_value"]))
        r = {k: rounded(v) or "–" for k, v in pairs}
        name = VARIANT_NAMES.get(c["variant"], c["variant"])
        lines.append(f"paper vs reference preset, {c['dataset']} {name}: "
                     f"{r['paper']} vs {r['ref']}, difference {r['diff']} ± {r['se']}, Welch p = {r['p']}: "
                     f"{c['verdict']}")
    lines.append(f"runs' commits: {commits_text(result.get('commits'))}")
    sources = result.get("sources") or {}
    if sources:
        lines += [f"sources of {dataset}: {', '.join(names)}" for dataset, names in sources.items()]
    else:
        lines.append("sources: no runs yet, only the paper's numbers")
    lines.append("numbers on different data (generated vs D4RL vs Minari) are not comparable")
    lines.append(f"exported by: {prov.get('exporter_commit') or 'unknown'} "
                 f"at {prov.get('exported_at') or 'unknown'} (UTC)")
    return [_one_line(line) for line in lines]


def _verdict_lines(result: Mapping[str, Any]) -> list[str]:
    return [_one_line(str(v.get("text") or "")) for v in result.get("verdicts") or [] if v.get("text")]


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# -- the formats ----------------------------------------------------------------------------------
def _csv(result: Mapping[str, Any], prov: Mapping[str, Any]) -> str:
    cols = csv_columns(str(result.get("table")))
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([key for key, _, _ in cols])
    for row in result.get("rows") or []:
        writer.writerow([_exact(value(row)) for _, value, _ in cols])
    for line in footer_lines(result, prov) + [f"claim: {t}" for t in _verdict_lines(result)]:
        out.write(f"# {line}\n")
    return out.getvalue()


def _md_cell(text: str | None) -> str:
    return EMPTY["md"] if text is None else text.replace("\\", "\\\\").replace("|", "\\|")


def _markdown(result: Mapping[str, Any], prov: Mapping[str, Any]) -> str:
    cols = columns(str(result.get("table")))
    text = [f"## {_one_line(str(result.get('title') or result.get('table')))}", "",
            "| " + " | ".join(head for _, _, head in cols) + " |",
            "|" + "|".join("---" if key in TEXT_COLUMNS else "---:"
                           for key, _, _ in cols) + "|"]
    for row in result.get("rows") or []:
        text.append("| " + " | ".join(_md_cell(_readable(key, value(row))) for key, value, _ in cols) + " |")
    verdicts = _verdict_lines(result)
    if verdicts:
        text += ["", "### The paper's claims, checked", ""] + [f"- {_md_cell(v)}" for v in verdicts]
    footer = footer_lines(result, prov)  # one paragraph, each line ended by a hard break (a backslash)
    text += ["", "\n".join([f"*{_md_cell(footer[0])}.*\\"] + [f"{_md_cell(line)}.\\" for line in footer[1:-1]]
                           + [f"{_md_cell(footer[-1])}."])]
    return "\n".join(text) + "\n"


_TEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}
_TEX_RE = re.compile("|".join(re.escape(c) for c in _TEX_SPECIAL))


def tex_escape(text: str) -> str:
    """`text` safe in LaTeX's text mode."""
    return _TEX_RE.sub(lambda m: _TEX_SPECIAL[m.group(0)], text)


def _tex_float(text: str) -> str:
    """A `rounded` number in math mode's terms: 3.86e-05 is 3.86 \\times 10^{-5}."""
    if "e" not in text:
        return text
    mantissa, exponent = text.split("e")
    return f"{mantissa} \\times 10^{{{int(exponent)}}}"


def _tex_number(value: Any, se: Any = None) -> str:
    mean = rounded(value)
    if mean is None:
        return EMPTY["tex"]
    err = rounded(se)
    return f"${_tex_float(mean)}" + (f" \\pm {_tex_float(err)}$" if err is not None else "$")


def _tex(result: Mapping[str, Any], prov: Mapping[str, Any]) -> str:
    table = str(result.get("table"))
    cols: list[tuple[str, Callable[[Row], str]]] = [
        ("Dataset", lambda r: tex_escape(str(r.get("dataset")))),
        ("Variant", lambda r: tex_escape(_readable("variant", r.get("variant")) or "")),
        ("Ours", lambda r: _tex_number(r.get("mean"), r.get("se"))),
        ("$n$", lambda r: _readable("n", r.get("n")) or EMPTY["tex"]),
        ("$p$ vs DT", lambda r: _tex_number(r.get("p_vs_dt"))),
        ("Paper", lambda r: _tex_number(r.get("paper_mean"), r.get("paper_se")))]
    if table == "overhead":
        cols += [(r"\% over DT", lambda r: _tex_number(r.get("gain_pct"))),
                 (r"Paper \% over DT", lambda r: _tex_number(r.get("paper_gain_pct")))]
    for key, value, head in _TAIL:
        cols.append((tex_escape(head), lambda r, key=key, value=value: _tex_text(key, value(r))))
    align = "ll" + "r" * (len(cols) - 4) + "ll"
    lines = [f"% {line}" for line in footer_lines(result, prov)[:1]]
    lines += [r"% needs \usepackage{booktabs}", f"\\begin{{tabular}}{{{align}}}", r"\toprule",
              " & ".join(head for head, _ in cols) + r" \\", r"\midrule"]
    lines += [" & ".join(cell(row) for _, cell in cols) + r" \\" for row in result.get("rows") or []]
    lines += [r"\bottomrule", r"\end{tabular}"]
    lines += [f"% {line}" for line in footer_lines(result, prov)]
    lines += [f"% claim: {v}" for v in _verdict_lines(result)]
    return "\n".join(lines) + "\n"


def _tex_text(key: str, value: Any) -> str:
    text = _readable(key, value)
    if text is None:
        return EMPTY["tex"]
    return tex_escape(text).replace(" \\%", "~\\%")  # 10~\% (the fraction)


_RENDERERS: dict[str, Callable[[Mapping[str, Any], Mapping[str, Any]], str]] = {
    "csv": _csv, "md": _markdown, "tex": _tex}
_EXTENSIONS = {"csv": "csv", "md": "md", "tex": "tex"}


def filename(result: Mapping[str, Any], fmt: str) -> str:
    """``condt-<table>-<view>-<score>.<ext>``."""
    parts = [str(result.get(k) or d) for k, d in (("table", "table"), ("view", "last"), ("score", "return"))]
    return "condt-" + "-".join(re.sub(r"[^A-Za-z0-9_.]", "_", p) for p in parts) + f".{_EXTENSIONS[fmt]}"


def render(result: Mapping[str, Any], fmt: str,
           provenance: Mapping[str, Any] | None = None) -> tuple[bytes, str, str]:
    """(body, media type, file name) of `result` (a `results_table`) as `fmt`: "csv", "md" or
    "tex". `provenance` (`export_provenance()` by default) supplies the exporter's commit and the
    time; the runs' commits come from `result` (its ``commits``)."""
    if fmt not in _RENDERERS:
        raise ValueError(f"unknown export format '{fmt}'; formats: {', '.join(FORMATS)}")
    prov = provenance if provenance is not None else export_provenance()
    return _RENDERERS[fmt](result, prov).encode("utf-8"), MEDIA_TYPES[fmt], filename(result, fmt)

