"""Plotly figure builders for the dashboard: Fig. 3, Fig. 4 and a run's learning curves.

Every builder takes the plain dicts of `service.sweeps` / `service.results` (see docs/service-contract.md) and
returns a `plotly.graph_objects.Figure`; nothing here reads a database or MLflow. Pages embed
`figure_json(fig)` and `static/dashboard.js` draws it with the locally served plotly.min.js
(never the CDN: the machines are offline).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

# pandas is imported here, when the app is made, not lazily by plotly in a request thread while
# the service's Ray Tune warm-up thread imports it too: the page then met a half-made module
# ("partially initialized module 'pandas' has no attribute 'Series'") and failed with a 500
import pandas  # noqa: F401
import plotly.graph_objects as go
import plotly.io as pio

from condt import mlflow_names as names
from condt.config import VARIANT_LABELS, VARIANTS, is_contrastive

Points = Sequence[Mapping[str, Any]]  # [{step, value}]

LOSS_LABELS = {"sim_rcrl": "L_SimRCRL", "rcrl": "L_RCRL", "ntxent": "NT-Xent"}
# Okabe-Ito: distinguishable for colour-blind readers, one colour per variant (and loss).
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
VARIANT_COLOURS = dict(zip(VARIANTS, PALETTE, strict=False))
_FONT = "system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif"


def _layout(fig: go.Figure, title: str, *, height: int = 340, **extra: Any) -> go.Figure:
    fig.update_layout(
        title={"text": title, "x": 0.0, "xanchor": "left", "font": {"size": 15}},
        template="plotly_white", height=height, font={"family": _FONT, "size": 12},
        margin={"l": 56, "r": 16, "t": 48, "b": 48},
        legend={"orientation": "h", "yanchor": "top", "y": -0.18, "x": 0.0},
        hovermode="closest", **extra)
    return fig


def _xy(points: Points | None) -> tuple[list[float], list[float]]:
    """Steps and values of a metric history, sorted by step, non-finite values dropped."""
    pairs = sorted((float(p["step"]), float(p["value"])) for p in points or []
                   if p.get("value") is not None and math.isfinite(float(p["value"])))
    return [s for s, _ in pairs], [v for _, v in pairs]


def variant_label(variant: str) -> str:
    return VARIANT_LABELS.get(variant, variant)


def series_label(variant: str, loss: str | None) -> str:
    """"ConDT · L_SimRCRL" for the contrastive variants; the variant's name for the others (the
    resolved config names a loss for every variant, but only the contrastive ones train with it)."""
    if loss and is_contrastive(variant):
        return f"{variant_label(variant)} · {LOSS_LABELS.get(loss, loss)}"
    return variant_label(variant)


def _colour(key: str, index: dict[str, str]) -> str:
    if key not in index:
        index[key] = PALETTE[len(index) % len(PALETTE)]
    return index[key]


def _series_order(curves: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    rank = {v: i for i, v in enumerate(VARIANTS)}
    return sorted(curves, key=lambda c: (rank.get(c["variant"], 99), str(c.get("loss") or ""),
                                         str(c.get("dataset", "")), int(c.get("seed", 0)), c["run_id"]))


# -- Fig. 3 -----------------------------------------------------------------------------------
def similarity_figure(curves: Sequence[Mapping[str, Any]], which: str = "positive",
                      title: str | None = None) -> go.Figure:
    """Fig. 3a (``which="positive"``) or 3b (``"negative"``): mean cosine similarity of probe
    samples in the same (positive) or different (negative) return buckets over training steps.

    One line per run; runs of the same variant and loss share a colour and a legend entry.
    """
    if which not in ("positive", "negative"):
        raise ValueError("which must be 'positive' or 'negative'")
    fig = go.Figure()
    colours: dict[str, str] = {}
    shown: set[str] = set()
    datasets = {c.get("dataset") for c in curves}
    for c in _series_order(curves):
        label = series_label(c["variant"], c.get("loss"))
        x, y = _xy(c.get(which))
        if not x:
            continue
        where = "" if len(datasets) == 1 else f" on {c.get('dataset')}"
        fig.add_trace(go.Scatter(
            x=x, y=y, mode="lines+markers" if len(x) < 30 else "lines", name=label,
            legendgroup=label, showlegend=label not in shown,
            line={"color": _colour(label, colours), "width": 2},
            marker={"size": 5},
            hovertemplate=(f"{label}{where}, seed {c.get('seed')} (run {c['run_id']})"
                           "<br>step %{x}<br>cosine %{y:.3f}<extra></extra>")))
        shown.add(label)
    name = "Positive" if which == "positive" else "Negative"
    pairs = "same return bucket" if which == "positive" else "different return buckets"
    _layout(fig, title or f"{name} cosine similarity ({pairs})")
    fig.update_xaxes(title_text="training step")
    fig.update_yaxes(title_text="cosine similarity", zeroline=True)
    return fig


# -- Fig. 4 -----------------------------------------------------------------------------------
def pick_tsne_exports(exports: Sequence[Mapping[str, Any]], seed: int | None = None
                      ) -> list[Mapping[str, Any]]:
    """One export per variant (the requested seed, else the lowest), DT first as in Fig. 4."""
    chosen: dict[str, Mapping[str, Any]] = {}
    for e in sorted(exports, key=lambda e: (int(e.get("seed", 0)), e["run_id"])):
        if seed is not None and int(e.get("seed", 0)) != seed:
            continue
        chosen.setdefault(e["variant"], e)
    return _series_order(chosen.values())


def _quality_text(quality: Mapping[str, Any] | None) -> str:
    q = quality or {}
    parts = []
    if q.get("silhouette") is not None:
        parts.append(f"silhouette {q['silhouette']:.2f}")
    if q.get("knn_purity") is not None:
        chance = q.get("chance_purity")
        parts.append(f"kNN purity {q['knn_purity']:.2f}"
                     + (f" (chance {chance:.2f})" if chance is not None else ""))
    return ", ".join(parts)


def bucket_range(exports: Iterable[Mapping[str, Any]]) -> tuple[float, float]:
    values = [float(b) for e in exports for b in e.get("buckets") or []]
    return (min(values), max(values)) if values else (0.0, 1.0)


def tsne_figure(export: Mapping[str, Any], cmin: float | None = None, cmax: float | None = None,
                title: str | None = None) -> go.Figure:
    """Fig. 4: the 2-D t-SNE of one run's state-action embeddings, coloured by return bucket.

    Pass the same `cmin`/`cmax` (see `bucket_range`) to panels shown side by side so one colour
    means one bucket in all of them.
    """
    buckets = [float(b) for b in export.get("buckets") or []]
    lo, hi = (cmin, cmax) if cmin is not None and cmax is not None else bucket_range([export])
    fig = go.Figure(go.Scatter(
        x=list(export.get("x") or []), y=list(export.get("y") or []), mode="markers",
        marker={"color": buckets, "colorscale": "Viridis", "cmin": lo, "cmax": hi, "size": 7,
                "opacity": 0.85, "line": {"width": 0.5, "color": "white"},
                "colorbar": {"title": {"text": "return<br>bucket"}, "thickness": 12,
                             **({"dtick": 1} if hi - lo <= 12 else {})}},
        hovertemplate="bucket %{marker.color}<extra></extra>", showlegend=False))
    label = variant_label(export["variant"])
    quality = _quality_text(export.get("quality"))
    heading = title or f"{label} on {export.get('dataset')}, seed {export.get('seed')}"
    if quality:
        heading += f"<br><sup>{quality} (latents, cosine)</sup>"
    _layout(fig, heading, height=380)
    fig.update_layout(margin={"l": 24, "r": 8, "t": 64, "b": 24})
    fig.update_xaxes(showticklabels=False, title_text="", zeroline=False)
    fig.update_yaxes(showticklabels=False, title_text="", zeroline=False, scaleanchor="x",
                     scaleratio=1)
    return fig


# -- a run's learning curves --------------------------------------------------------------------
def loss_figure(metrics: Mapping[str, Points]) -> go.Figure:
    """Training losses over steps: L_DT (Eq. 1) and the contrastive term, if the run has one."""
    fig = go.Figure()
    labels = {names.LOSS_DT: "L_DT (action loss)", names.LOSS_CONTRASTIVE: "contrastive loss"}
    extra = sorted(k for k in metrics if k.startswith(names.LOSS_PREFIX) and k not in labels)
    for i, key in enumerate([k for k in labels if k in metrics] + extra):
        x, y = _xy(metrics[key])
        if x:
            fig.add_trace(go.Scatter(x=x, y=y, mode="lines", name=labels.get(key, key),
                                     line={"color": PALETTE[i % len(PALETTE)], "width": 2},
                                     hovertemplate="step %{x}<br>%{y:.4g}<extra>" + key + "</extra>"))
    _layout(fig, "Training losses")
    fig.update_xaxes(title_text="training step")
    fig.update_yaxes(title_text="loss")
    return fig


def eval_figure(metrics: Mapping[str, Points], score: str = "return") -> go.Figure:
    """Evaluation return over steps (mean ± std over the evaluation episodes)."""
    key = names.EVAL_RETURN if score == "return" else names.EVAL_NORMALIZED
    x, y = _xy(metrics.get(key))
    fig = go.Figure()
    if score == "return" and x:
        sx, sd = _xy(metrics.get(names.EVAL_RETURN_STD))
        std = dict(zip(sx, sd, strict=True))
        if all(s in std for s in x):
            upper = [m + std[s] for s, m in zip(x, y, strict=True)]
            lower = [m - std[s] for s, m in zip(x, y, strict=True)]
            fig.add_trace(go.Scatter(x=x + x[::-1], y=upper + lower[::-1], fill="toself", mode="lines",
                                     fillcolor="rgba(0,114,178,0.15)", line={"width": 0},
                                     hoverinfo="skip", name="± std over episodes"))
    if x:
        fig.add_trace(go.Scatter(x=x, y=y, mode="lines+markers", name="mean episode return"
                                 if score == "return" else "normalised score",
                                 line={"color": PALETTE[0], "width": 2},
                                 hovertemplate="step %{x}<br>%{y:.1f}<extra></extra>"))
    _layout(fig, "Evaluation return" if score == "return" else "Normalised score (D4RL ×100)")
    fig.update_xaxes(title_text="training step")
    fig.update_yaxes(title_text="return" if score == "return" else "normalised score")
    return fig


def learning_curve_figure(entry: Mapping[str, Any], score: str = "return") -> go.Figure:
    """One dataset's learning curves: each variant's evaluation over main steps, mean ± SE over
    seeds (`service.results.learning_curves`)."""
    fig = go.Figure()
    rank = {v: i for i, v in enumerate(VARIANTS)}
    for curve in sorted(entry.get("variants") or [], key=lambda c: rank.get(c["variant"], 99)):
        x, y, se = list(curve["steps"]), list(curve["mean"]), list(curve["se"])
        colour = VARIANT_COLOURS.get(curve["variant"], PALETTE[-1])
        name = f"{variant_label(curve['variant'])} (n={curve['n']})"
        if x and all(e is not None for e in se):
            upper = [m + e for m, e in zip(y, se, strict=True)]
            lower = [m - e for m, e in zip(y, se, strict=True)]
            r, g, b = (int(colour[i:i + 2], 16) for i in (1, 3, 5))
            fig.add_trace(go.Scatter(x=x + x[::-1], y=upper + lower[::-1], fill="toself", mode="lines",
                                     fillcolor=f"rgba({r},{g},{b},0.15)", line={"width": 0},
                                     hoverinfo="skip", showlegend=False, legendgroup=curve["variant"]))
        fig.add_trace(go.Scatter(x=x, y=y, mode="lines+markers", name=name, legendgroup=curve["variant"],
                                 line={"color": colour, "width": 2},
                                 hovertemplate=f"{variant_label(curve['variant'])}<br>main step %{{x}}"
                                               "<br>%{y:.1f}<extra></extra>"))
    what = "return" if score == "return" else "normalised score"
    _layout(fig, f"{entry.get('dataset')}: evaluation {what}, mean ± SE over seeds")
    fig.update_xaxes(title_text="main-phase step (after any pre-training)")
    fig.update_yaxes(title_text=what)
    return fig


def run_similarity_curve(run: Mapping[str, Any], metrics: Mapping[str, Points],
                         loss: str | None) -> dict[str, Any]:
    """A run's own similarity/* histories in the shape of `service.results.similarity_curves`
    (`loss`: its contrastive.loss)."""
    return {"run_id": run["id"], "variant": run["variant"], "dataset": run["dataset"],
            "seed": run["seed"], "loss": loss,
            "positive": list(metrics.get(names.SIMILARITY_POSITIVE) or []),
            "negative": list(metrics.get(names.SIMILARITY_NEGATIVE) or [])}


# the state readers (condt.state_probe): token x reader, each drawn with its 95 % interval
STATE_READERS = {("post", "linear"): "state: GPT input, linear",
                 ("post", "knn"): "state: GPT input, k-NN",
                 ("post", "bucket"): "state: GPT input, linear per bucket",
                 ("pre", "linear"): "state: before LayerNorm, linear",
                 ("pre", "knn"): "state: before LayerNorm, k-NN",
                 ("pre", "bucket"): "state: before LayerNorm, linear per bucket"}
PROBE_SERIES = {names.PROBE_ACTION_R2: "action (from the action token), R²",
                names.PROBE_ACTION_ACC: "action (from the action token), accuracy",
                names.PROBE_RETURN_R2: "return-to-go (from the state token), R²"}


def probe_figure(metrics: Mapping[str, Points]) -> go.Figure:
    """The state-information probe of a run over training steps: the held-out R² of each state
    reader on each token with its 95 % interval (error bars) and, in the hover, its null; the
    action and return read linearly from the GPT's input (dotted)."""
    fig = go.Figure()
    for i, ((token, reader), label) in enumerate(STATE_READERS.items()):
        key = names.probe_state(token, reader)
        x, y = _xy(metrics.get(key))
        if not x:
            continue
        lo, hi, null = (dict(zip(*_xy(metrics.get(names.probe_state(token, reader, s))), strict=True))
                        for s in ("lo", "hi", "null"))
        err = {"type": "data", "symmetric": False, "visible": True,
               "array": [hi.get(s, v) - v for s, v in zip(x, y, strict=True)],
               "arrayminus": [v - lo.get(s, v) for s, v in zip(x, y, strict=True)]}
        fig.add_trace(go.Scatter(
            x=x, y=y, mode="lines+markers", name=label, error_y=err,
            customdata=[null.get(s) for s in x],
            line={"color": PALETTE[i % len(PALETTE)], "width": 2,
                  "dash": "solid" if token == "pre" else "dash"},
            hovertemplate="step %{x}<br>%{y:.3f} (null %{customdata:.3f})<extra>" + key + "</extra>"))
    for i, (key, name) in enumerate(PROBE_SERIES.items()):
        x, y = _xy(metrics.get(key))
        if x:
            fig.add_trace(go.Scatter(x=x, y=y, mode="lines+markers", name=name,
                                     line={"color": PALETTE[(i + len(STATE_READERS)) % len(PALETTE)],
                                           "width": 1, "dash": "dot"},
                                     hovertemplate="step %{x}<br>%{y:.3f}<extra>" + key + "</extra>"))
    _layout(fig, "What the tokens still carry (held-out probes, 95 % intervals)")
    fig.update_xaxes(title_text="training step")
    fig.update_yaxes(title_text="R² (accuracy for discrete actions)", range=[-0.1, 1.05])
    return fig


def probe_curves_figure(entry: Mapping[str, Any]) -> go.Figure:
    """One dataset's state-information probe per variant (and preset): mean ± SE over seeds of
    the held-out state R² (`service.results.probe_curves`)."""
    fig = go.Figure()
    rank = {v: i for i, v in enumerate(VARIANTS)}
    for curve in sorted(entry.get("variants") or [], key=lambda c: rank.get(c["variant"], 99)):
        x, y, se = list(curve["steps"]), list(curve["mean"]), list(curve["se"])
        colour = VARIANT_COLOURS.get(curve["variant"], PALETTE[-1])
        preset = "" if curve.get("fidelity") in (None, "paper") else f", {curve['fidelity']} preset"
        name = f"{variant_label(curve['variant'])}{preset} (n={curve['n']})"
        err = {"type": "data", "array": [e or 0.0 for e in se], "visible": True}
        fig.add_trace(go.Scatter(x=x, y=y, mode="lines+markers", name=name, error_y=err,
                                 line={"color": colour, "width": 2,
                                       "dash": "dash" if preset else "solid"},
                                 hovertemplate=name + "<br>step %{x}<br>R² %{y:.3f}<extra></extra>"))
    _layout(fig, f"{entry.get('dataset')}: state information in the state tokens, mean ± SE over seeds",
            showlegend=True)
    fig.update_xaxes(title_text="training step (pre-training first)")
    fig.update_yaxes(title_text="held-out state R²", range=[-0.1, 1.05])
    return fig


def mark_pretraining(fig: go.Figure, pretrain_steps: int | None) -> go.Figure:
    """Shade the L_SimRCRL-only pre-training steps (Eq. 5's pre-training mode) of a run's plot:
    its steps count before the main phase's on the same axis."""
    if pretrain_steps:
        fig.add_vrect(x0=0, x1=pretrain_steps, fillcolor="rgba(230,159,0,0.12)", line_width=0,
                      layer="below", annotation_text="pre-training", annotation_position="top left",
                      annotation_font_size=11)
    return fig


def search_figure(results: Mapping[str, Any]) -> go.Figure:
    """A search's parallel coordinates: a vertical axis per search key and one for the metric, one
    line per configuration across them, coloured by the metric (best: yellow). Each axis runs
    from its smallest to its largest value (log10 for a key that spans decades; a categorical one
    by its choices). Drawn as SVG lines (plotly's Parcoords needs WebGL, which many headless and
    remote browsers lack). A configuration with no finished run shows its early-stopped runs'."""
    from plotly.colors import sample_colorscale

    configs = [c for c in results.get("configurations") or [] if c.get("value") is not None]
    metric = results.get("metric", "metric")
    axes = list(results.get("axes") or [])
    fig = go.Figure()
    if configs:
        columns = [_dimension(key, [c["params"].get(key) for c in configs]) for key in axes]
        values = [float(c["value"]) for c in configs]
        columns.append(_dimension(metric, values))
        lo, hi = min(values), max(values)
        best_high = results.get("mode", "max") != "min"
        shade = [((v - lo) / (hi - lo) if hi > lo else 1.0) for v in values]
        colours = sample_colorscale("Viridis", [x if best_high else 1 - x for x in shade])
        xs = list(range(len(columns)))
        for i, c in enumerate(configs):
            params = "<br>".join(f"{k} = {_plain(c['params'].get(k))}" for k in axes)
            se = f" ± {c['se']:.4g}" if c.get("se") is not None else ""
            shown = f"{values[i]:.4g}{se}" + ("" if c.get("mean") is not None else " (early-stopped)")
            fig.add_trace(go.Scatter(
                x=xs, y=[col["y"][i] for col in columns], mode="lines+markers",
                line={"color": colours[i], "width": 2.5 if c.get("rank") == 1 else 1.5},
                marker={"size": 6, "color": colours[i]}, name=f"#{c['index']}", showlegend=False,
                hovertemplate=(f"configuration #{c['index']}<br>{params}<br>{metric} = {shown}"
                               "<extra></extra>")))
        fig.add_trace(go.Scatter(  # the colour bar alone
            x=[None], y=[None], mode="markers", showlegend=False, hoverinfo="skip",
            marker={"colorscale": "Viridis", "reversescale": not best_high, "cmin": lo, "cmax": hi,
                    "color": [lo], "showscale": True,
                    "colorbar": {"title": {"text": metric}, "thickness": 12}}))
        for x, col in zip(xs, columns, strict=True):
            fig.add_vline(x=x, line_color="#888", line_width=1)
            fig.add_annotation(x=x, y=1.0, text=col["top"], showarrow=False, yshift=10, font={"size": 11})
            fig.add_annotation(x=x, y=0.0, text=col["bottom"], showarrow=False, yshift=-10, font={"size": 11})
        fig.update_xaxes(tickvals=xs, ticktext=[col["label"] for col in columns], range=[-0.3, len(xs) - 0.7],
                         showgrid=False, zeroline=False)
        fig.update_yaxes(range=[-0.12, 1.12], showticklabels=False, showgrid=False, zeroline=False)
    _layout(fig, f"Search axes vs {metric}", height=380)
    return fig.update_layout(margin={"l": 40, "r": 24, "t": 56, "b": 48})


def _plain(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


UNSET = "(as set)"


def _dimension(key: str, values: list[Any]) -> dict[str, Any]:
    """One axis: each configuration's position on it (0..1) and the labels of its ends."""
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    if numeric:
        log = all(v > 0 for v in values) and max(values) / min(values) >= 20  # spans decades
        pos = [math.log10(v) for v in values] if log else [float(v) for v in values]
        lo, hi = min(pos), max(pos)
        y = [((p - lo) / (hi - lo) if hi > lo else 0.5) for p in pos]
        return {"label": f"{key} (log)" if log else key, "y": y,
                "top": _plain(max(values)), "bottom": _plain(min(values)) if hi > lo else ""}
    # a listed configuration that leaves the key alone: as the sweep's config and the preset set it
    names = [UNSET if v is None else str(v) for v in values]
    choices = sorted(set(names))
    step = 1.0 / max(1, len(choices) - 1)
    y = [choices.index(n) * step if len(choices) > 1 else 0.5 for n in names]
    return {"label": key, "y": y, "top": choices[-1], "bottom": choices[0] if len(choices) > 1 else ""}


def has_points(fig: go.Figure) -> bool:
    return any(len([x for x in t.x or () if x is not None]) for t in fig.data)


# -- embedding in pages -----------------------------------------------------------------------
PLOTLY_CONFIG = {"responsive": True, "displaylogo": False,
                 "modeBarButtonsToRemove": ["lasso2d", "select2d"]}


def figure_json(fig: go.Figure) -> str:
    """The figure as JSON safe to place inside ``<script type="application/json">``."""
    text = pio.to_json(fig, validate=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
