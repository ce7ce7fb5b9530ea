"""`condt bench`: the JSON shape of its figures, and the interleaving of the timed calls."""

from __future__ import annotations

import json

from condt import bench


def test_interleaved_alternates_the_candidates_within_each_repetition():
    calls: list[str] = []
    res = bench.interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")},
                             reps=3, inner=2, warmup=1)
    assert calls == ["a", "b"] + ["a", "a", "b", "b"] * 3
    assert set(res) == {"a", "b"} and all(len(v) == 3 for v in res.values())


def test_overhead_bench_prints_the_figures_as_json(capsys):
    assert bench.main("overhead", as_json=True, reps=1) == 0
    out = json.loads(capsys.readouterr().out)
    figs = out["figures"]
    assert len(figs) == 2
    for f in figs:
        assert {"name", "unit", "ours", "peer", "ratio", "target", "pass"} <= set(f)
        assert f["ours"] > 0 and f["peer"] > 0
        assert abs(f["ratio"] - f["peer"] / f["ours"]) < 1e-2 * f["ratio"]
        assert f["pass"] == (f["ratio"] >= f["target"])
        for side in ("ours", "peer"):  # every figure reports its spread, derived totals too
            lo, hi = f[f"{side}_min_max"]
            assert 0 < lo <= f[side] <= hi, (f["name"], side, lo, f[side], hi)
    assert figs[0]["target"] == round(1 / 1.10, 3)


def test_format_table_marks_failures():
    fig = bench.Figure("x", "s", ours=2.0, peer=3.0, ratio=1.5, target=2.0)
    assert not fig.passed and "NO" in bench.format_table([fig])
