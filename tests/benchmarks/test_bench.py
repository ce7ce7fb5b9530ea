"""`benchmarks/figures.py` (what `make bench` runs): the JSON shape of its figures, the
interleaving of the timed calls, and its command line."""

from __future__ import annotations

import json

import common
import figures
import pytest
import small_datasets


def test_interleaved_alternates_the_candidates_within_each_repetition():
    calls: list[str] = []
    res = common.interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")},
                             reps=3, inner=2, warmup=1)
    assert calls == ["a", "b"] + ["a", "a", "b", "b"] * 3
    assert set(res) == {"a", "b"} and all(len(v) == 3 for v in res.values())


def test_overhead_bench_prints_the_figures_as_json(capsys):
    assert figures.main(["overhead", "--json", "--reps", "1", "--steady-s", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    for when in ("before", "after"):  # how steady the host was either side of the figures
        st = out["host_steadiness"][when]
        assert st["samples"] >= 10 and 0 < st["min"] <= st["p10"] <= st["median"] <= st["p90"] <= st["max"]
        assert st["spread"] == st["p90"] / st["p10"] >= 1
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
    for f in figs:  # the CPU it ran on, and the spread of the per-repetition ratios
        assert f["cpu"] and f["cpu"] == common.cpu_short()
        lo, med, hi = f["ratio_min_median_max"]
        assert 0 < lo <= med <= hi


def test_a_figure_prints_its_cpu_spread_and_target_and_may_pass_by_its_limit():
    fig = figures._paired("eval", "s", [2.0, 2.2, 2.1], [9.0, 8.8, 9.9], 8.0, "n", limit=1.95,
                          limit_factor=1.1)
    fig.cpu = "Some CPU (avx2)"
    assert fig.ours == 2.1 and fig.peer == 9.0 and fig.ours_range == (2.0, 2.2)
    # per repetition: 9.0 / 2.0, 8.8 / 2.2, 9.9 / 2.1
    assert fig.ratio_range == (8.8 / 2.2, 9.9 / 2.1) and fig.ratio_median == 9.0 / 2.0
    assert fig.ratio < 8.0 and fig.passed  # 2.1 s is within 1.1 x the 1.95 s limit
    table = figures.format_table([fig])
    assert "on Some CPU (avx2)" in table
    assert "ours 2.00 / 2.10 / 2.20, peer 8.80 / 9.00 / 9.90, ratio 4.00 / 4.50 / 4.71" in table
    assert "target >= 8x or <= 1.1x its limit (1.95 s): met" in table
    fig.limit = 1.5  # 2.1 s > 1.65 s: neither way
    assert not fig.passed and "NOT met" in figures.format_table([fig])


def test_a_figure_with_a_limit_per_repetition_passes_by_the_median_of_ours_over_each():
    """The limit measured in each repetition: ours' median over one limit would pass (2.1 s is
    within 1.1 x 1.95 s), but repetition by repetition ours is 1.2 x its limit twice in three."""
    fig = figures._paired("eval", "s", [2.0, 2.2, 2.1], [9.0, 8.8, 9.9], 8.0, "n", limit=1.95,
                          limit_factor=1.1, limit_ratios=(1.0, 1.2, 1.2))
    assert not fig.passed
    assert "ours over the limit of its repetition 1.00 / 1.20 / 1.20): NOT met" in figures.format_table([fig])
    fig.limit_ratios = (1.0, 1.05, 1.2)
    assert fig.passed and fig.row()["limit_ratios"] == [1.0, 1.05, 1.2]


def test_format_table_marks_failures():
    fig = figures.Figure("x", "s", ours=2.0, peer=3.0, ratio=1.5, target=2.0)
    assert not fig.passed and "NO" in figures.format_table([fig])


@pytest.mark.parametrize("argv, message", [
    (["overhead", "--reps", "0"], "must be at least 1, got 0"),
    (["overhead", "--reps", "two"], "not an integer: 'two'"),
    (["train"], "invalid choice: 'train'"),
])
def test_bad_arguments_are_refused_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        figures.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_the_benchmarks_use_the_tests_dataset_not_a_copy():
    assert common.rollout_dataset is small_datasets.rollout_dataset


def test_the_header_names_the_cpu_and_a_figure_it_cannot_run_says_so(monkeypatch, capsys):
    """A CPU without bf16 (no fused oneDNN bf16 linear or no native bf16): the bf16 train-step
    figure says "not supported on this CPU", neither passes nor fails, and the others run."""
    from condt.models.fast import capability

    assert capability.probe().model in common.cpu_header()
    monkeypatch.setattr(figures, "bf16_supported", lambda: False)
    monkeypatch.setattr(figures, "bench_dataset", lambda: small_datasets.rollout_dataset(
        episodes=8, max_steps=100))
    figs = figures.bench_train_step(reps=1, inner=1)
    by_name = {f.name: f for f in figs}
    bf16 = by_name["train step, DT, bf16 autocast (pipeline)"]
    assert not bf16.supported and not bf16.passed and bf16.row()["supported"] is False
    assert "not supported on this CPU" in bf16.note
    fp32 = by_name["train step, DT, fp32 (pipeline)"]
    assert fp32.supported and fp32.ours > 0 and fp32.peer > 0
    table = figures.format_table(figs)
    assert table.count("not supported on this CPU") == 2  # the row and its note


def test_the_step_breakdown_accounts_for_the_whole_profiled_step():
    """Every microsecond of the profiled step lands in one category (ops by kind, the samplers,
    the optimizer, and the time in no op), and the GEMM calls are replayed alone."""
    import step_breakdown

    ds = small_datasets.rollout_dataset(episodes=8, max_steps=100)
    trainer = figures.preset_trainer("condt", "reference", "main", ds)
    calls: dict = {}
    parts = step_breakdown.breakdown(trainer, steps=2, warmup=1, gemm_calls=calls)
    total = sum(parts[k] for k in step_breakdown.CATEGORIES)
    assert abs(total - parts["wall"]) <= 1e-6 * parts["wall"] + 1e-9
    from condt.models.fast import kernels

    for k in ("GEMMs", "other ops", "optimizer", "sampling"):
        assert parts[k] > 0, (k, parts)
    # our C++ kernels' time where they are built and on (CONDT_CPU_KERNELS=0: none at all)
    assert (parts["fused kernels"] > 0) is kernels.available(), parts
    assert parts["GEMMs alone"] > 0 and calls
    assert any(name == "mkldnn::_linear_pointwise" or name == "aten::mm" for name, _ in calls)
    assert "of the peak at these shapes" in step_breakdown.describe(parts, floor_ms=1.0)
    from condt.models.fast import capability

    if capability.probe().onednn_weight_grad:  # there the weight gradients are oneDNN's: GEMMs too
        bw = [v for (name, _), v in calls.items() if name == "aten::mkldnn_linear_backward_weights"]
        assert bw and all(alone > 0 for *_, alone in bw), calls.keys()


def test_the_breakdown_replays_each_gemm_in_the_dtype_it_ran_in():
    """A bf16 step's products are timed alone in bf16 (in fp32 they would look several times
    slower than they ran), and a missing or unknown dtype falls back to float32."""
    import step_breakdown
    import torch

    x, w, none = step_breakdown.replay_inputs([[4, 3], [5, 3], []], ["c10::BFloat16", "float", ""])
    assert x.dtype == torch.bfloat16 and x.shape == (4, 3) and w.dtype == torch.float32 and none is None
    assert [t.dtype for t in step_breakdown.replay_inputs([[2], [2]], ["c10::Half"])] == [
        torch.float16, torch.float32]
    if not common.bf16_supported():
        pytest.skip("no native bf16 here: the bf16 step is not profiled")
    trainer = figures.preset_trainer("dt", "paper", "main", small_datasets.rollout_dataset(
        episodes=8, max_steps=100), precision="bf16")
    calls: dict = {}
    parts = step_breakdown.breakdown(trainer, steps=1, warmup=1, gemm_calls=calls)
    assert parts["GEMMs alone"] > 0
    assert any("BFloat16" in key for _, key in calls)  # the calls' keys carry their dtypes


def test_every_preset_and_phase_is_a_figure_against_its_own_bound(monkeypatch):
    monkeypatch.setattr(figures, "bench_dataset", lambda: small_datasets.rollout_dataset(
        episodes=8, max_steps=100))
    figs = figures.bench_step_bounds(reps=1, inner=1, profiled=1)
    assert len(figs) == len(figures.PRESET_STEPS) == 6
    for f, (variant, fidelity, phase) in zip(figs, figures.PRESET_STEPS, strict=True):
        assert f"{variant}, {fidelity} preset, {phase} phase" in f.name
        assert f.target == 0.8 and 0 < f.ratio < 1  # no step beats its FLOPs at the matmul peak
        assert "GFLOP/step" in f.note and "Profiled step" in f.note
    with pytest.raises(ValueError, match="no pre-training phase"):
        figures.preset_trainer("dt", "paper", "pretrain", small_datasets.rollout_dataset(
            episodes=8, max_steps=100))
