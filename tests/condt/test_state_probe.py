"""The state-information probe's parts on data whose answer is known: the trajectory split, the
readers, the interval and the null, and the summary's flag."""

from __future__ import annotations

import numpy as np
import pytest

from condt import mlflow_names as names
from condt import state_probe as sp


def _episodes(n_episodes: int, length: int) -> np.ndarray:
    return np.repeat(np.arange(n_episodes), length)


def test_trajectory_split_keeps_each_trajectory_on_one_side():
    rng = np.random.default_rng(0)
    episodes = rng.permutation(_episodes(40, 25))[:600]
    split = sp.trajectory_split(episodes, np.random.default_rng(1))
    assert split.by == "trajectory"
    assert not set(episodes[split.fit]) & set(episodes[split.test])
    assert sorted(np.concatenate([split.fit, split.test])) == list(range(600))
    assert 0.2 <= len(split.test) / 600 <= 0.35
    # folds hold whole trajectories too
    for f in np.unique(split.folds):
        inside = set(episodes[split.fit][split.folds == f])
        assert not inside & set(episodes[split.fit][split.folds != f])


def test_one_trajectory_splits_by_row():
    split = sp.trajectory_split(np.zeros(100, dtype=int), np.random.default_rng(0))
    assert split.by == "row" and len(split.fit) == 75 and len(split.test) == 25


def _linear_data(n: int = 1200, d: int = 6, h: int = 32, noise: float = 0.0):
    rng = np.random.default_rng(0)
    s = rng.normal(size=(n, d))
    x = s @ rng.normal(size=(d, h)) + noise * rng.normal(size=(n, h))
    return s, x, _episodes(n // 20, 20)


@pytest.mark.parametrize("reader", ["linear", "knn"])
def test_readers_recover_a_code_and_their_null_does_not(reader):
    s, x, episodes = _linear_data(noise=0.1)
    split = sp.trajectory_split(episodes, np.random.default_rng(0))
    got = sp.read_out(reader, x, s, split, np.random.default_rng(0))
    assert got["r2"] > (0.95 if reader == "linear" else 0.6)
    assert got["lo"] <= got["r2"] <= got["hi"]
    assert got["null"] < 0.1  # shuffled targets: nothing to read (a k-NN mean scores about -1/k)
    random = sp.read_out(reader, np.random.default_rng(5).normal(size=x.shape), s, split,
                         np.random.default_rng(0))
    assert random["r2"] < 0.1


def test_the_bucket_reader_undoes_a_scale_per_bucket_that_a_linear_map_cannot():
    s, x, episodes = _linear_data()
    buckets = np.random.default_rng(1).integers(0, 5, size=len(s))
    scaled = x * np.array([0.05, 0.3, 1.0, 4.0, 20.0])[buckets][:, None]
    split = sp.trajectory_split(episodes, np.random.default_rng(0))
    linear = sp.read_out("linear", scaled, s, split, np.random.default_rng(0))
    bucket = sp.read_out("bucket", scaled, s, split, np.random.default_rng(0), buckets)
    knn = sp.read_out("knn", scaled, s, split, np.random.default_rng(0))
    assert bucket["r2"] > 0.99 > linear["hi"]
    assert knn["r2"] == pytest.approx(sp.read_out("knn", x, s, split, np.random.default_rng(0))["r2"])


def test_the_ridge_penalty_is_chosen_by_cross_validation():
    # nearly as many features as fit rows: an unpenalised fit chases the noise, CV picks a penalty
    rng = np.random.default_rng(0)
    x = rng.normal(size=(120, 90))
    y = x[:, :3] + 0.5 * rng.normal(size=(120, 3))
    split = sp.trajectory_split(_episodes(12, 10), rng)
    pred, choice = sp.linear_reader(x[split.fit], y[split.fit], x[split.test], split.folds)
    chosen = sp.r2_score(y[split.test], pred)
    tiny = sp.r2_score(y[split.test], sp._ridge_predictions(x[split.fit], y[split.fit], x[split.test],
                                                            [1e-9])[0])
    assert chosen > 0.3 > 0 > tiny and sp.ALPHAS[choice] > 1e-6


def test_the_kernel_form_fits_the_same_ridge():
    rng = np.random.default_rng(0)
    x, y, x_test = rng.normal(size=(40, 60)), rng.normal(size=(40, 2)), rng.normal(size=(10, 60))
    dual = sp._ridge_predictions(x, y, x_test, [0.1, 1.0])
    primal = sp._ridge_predictions(np.vstack([x, x.mean(0, keepdims=True).repeat(30, 0)]),
                                   np.vstack([y, y.mean(0, keepdims=True).repeat(30, 0)]), x_test, [0.1])
    assert dual[0].shape == (10, 2) and not np.allclose(dual[0], dual[1])
    # rows at the means add nothing to a centred fit: 70 rows take the d x d form, the same answer
    assert np.allclose(primal[0], dual[0], atol=1e-8)


def test_bootstrap_interval_narrows_with_more_trajectories():
    rng = np.random.default_rng(0)
    widths = []
    for n_ep in (10, 200):
        y = rng.normal(size=(n_ep * 10, 2))
        pred = y + 0.5 * rng.normal(size=y.shape)
        lo, hi = sp.bootstrap_interval(y, pred, _episodes(n_ep, 10), np.random.default_rng(0))
        assert lo <= sp.r2_score(y, pred) <= hi
        widths.append(hi - lo)
    assert widths[1] < widths[0] / 2


def _history(values: dict[tuple[str, str], list[tuple[float, float, float]]], steps=(0, 100, 200)):
    """{(token, reader): [(r2, lo, hi) per step]} -> the summary's histories."""
    out = {}
    for (token, reader), points in values.items():
        for stat, i in (("", 0), ("lo", 1), ("hi", 2)):
            out[names.probe_state(token, reader, stat)] = [(s, p[i])
                                                          for s, p in zip(steps, points, strict=True)]
    return out


def test_the_flag_needs_the_non_linear_pre_layernorm_reader_to_fall():
    visible_falls = [(0.8, 0.75, 0.85), (0.3, 0.25, 0.35), (0.2, 0.15, 0.25)]
    kept = [(0.9, 0.88, 0.92), (0.89, 0.86, 0.91), (0.9, 0.87, 0.93)]
    hidden = sp.state_information_summary(
        _history({("post", "linear"): visible_falls, ("pre", "knn"): kept}), pretrain_steps=100)
    assert hidden["lost"] is None and hidden["hidden"] is True
    assert "hidden, not erased" in hidden["message"]
    assert hidden["initial"] == 0.8 and hidden["after_pretrain"] == 0.3 and hidden["last"] == 0.2

    erased = sp.state_information_summary(
        _history({("post", "linear"): visible_falls,
                  ("pre", "knn"): [(0.9, 0.88, 0.92), (0.4, 0.3, 0.5), (0.4, 0.3, 0.5)]}),
        pretrain_steps=100)
    assert erased["lost"] == "pretrain" and erased["hidden"] is False
    assert "post_linear" in erased["message"] and "pre_knn" in erased["message"]

    # a fall inside the interval is no fall
    noisy = sp.state_information_summary(
        _history({("post", "linear"): visible_falls,
                  ("pre", "knn"): [(0.9, 0.8, 1.0), (0.85, 0.75, 0.95), (0.84, 0.7, 0.95)]}),
        pretrain_steps=100)
    assert noisy["lost"] is None


def test_a_small_fall_beyond_a_tight_interval_is_no_fall():
    """As measured on hopper-medium (ConDT, paper preset, 1 % budget): the pre-LayerNorm token's
    k-NN reader went 0.98 -> 0.95 with intervals a few thousandths wide, while the linear read-out
    of the GPT's input went 0.56 -> 0.26: the state is hidden, not erased."""
    visible = [(0.56, 0.55, 0.57), (0.25, 0.24, 0.26), (0.26, 0.25, 0.27)]
    tight = [(0.98, 0.978, 0.982), (0.95, 0.948, 0.952), (0.95, 0.948, 0.952)]
    summary = sp.state_information_summary(
        _history({("post", "linear"): visible, ("pre", "knn"): tight}), pretrain_steps=100)
    assert summary["lost"] is None and summary["hidden"] is True
    assert summary["readers"]["pre_knn"]["fell"] is None
    assert summary["readers"]["post_linear"]["fell"] == "pretrain"


def test_the_state_is_not_lost_while_another_reader_of_the_pre_layernorm_token_keeps_it():
    """As measured on halfcheetah-medium (ConDT pre-trained 1,000 steps at 6e-3, 1 % budget, three
    seeds): the pre-LayerNorm token's cosine k-NN reader fell 0.91 -> 0.60, its linear reader kept
    1.00 and the linear read-out of the GPT's input fell 0.37 -> 0.00. A reader that recovers the
    state shows it is in the token: hidden, not lost."""
    visible = [(0.37, 0.33, 0.41), (0.00, -0.01, 0.01), (0.00, -0.01, 0.01)]
    knn = [(0.91, 0.90, 0.92), (0.60, 0.58, 0.62), (0.64, 0.62, 0.66)]
    linear = [(1.00, 0.999, 1.0), (1.00, 0.999, 1.0), (1.00, 0.999, 1.0)]
    summary = sp.state_information_summary(
        _history({("post", "linear"): visible, ("pre", "knn"): knn, ("pre", "linear"): linear}),
        pretrain_steps=100)
    assert summary["readers"]["pre_knn"]["fell"] == "pretrain"
    assert summary["lost"] is None and summary["hidden"] is True
    assert "linear reader of the pre-LayerNorm token kept 1.00" in summary["message"]
    assert "knn reader fell from 0.91 to 0.60" in summary["message"]
    # once that reader falls too, nothing keeps the state: lost, in pre-training
    gone = [(1.00, 0.999, 1.0), (0.5, 0.45, 0.55), (0.5, 0.45, 0.55)]
    summary = sp.state_information_summary(
        _history({("post", "linear"): visible, ("pre", "knn"): knn, ("pre", "linear"): gone}),
        pretrain_steps=100)
    assert summary["lost"] == "pretrain" and "no reader of that token kept it" in summary["message"]


def test_a_run_with_only_the_old_probe_gets_no_flag():
    old = {names.probe_state("post", "linear"): [(0, 0.8), (100, 0.1)]}
    summary = sp.state_information_summary(old, pretrain_steps=100)
    assert summary["initial"] == 0.8 and summary["lost"] is None and summary["message"] is None
