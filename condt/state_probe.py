"""The state-information probe: how much of the state the transformer's input tokens carry, read
out three ways, so that a token whose state a linear map no longer finds can be told apart from
one that no longer holds it.

Two tokens per step are read (docs/fidelity.md, the probes):

- ``pre``: the state token as the embeddings make it, before the timestep embedding τ_t and
  the input LayerNorm: e_s(s) (DT), e_s(s) ⊙ z_g (Product variants), R_b e_s(s) (DT+Rot);
- ``post``: the token as the GPT sees it, after τ_t and the LayerNorm.

and three readers fit on the same steps:

- ``linear``: ridge regression, its penalty chosen by cross-validation over trajectories;
- ``knn``: k nearest neighbours in cosine distance, k chosen the same way. A
  positive rescaling of a token leaves its direction, so this reader is blind to a g-dependent
  scale that a linear map cannot undo;
- ``bucket``: one ridge per return bucket, where the variant conditions on the bucket (DT+Rot
  rotates by it, the Product variants scale by z_g); the bucket is given to the reader.

Steps are split into fit and held-out trajectories (3:1 by count), so a trajectory's neighbours
in time never sit on both sides. Every R² comes with a 95 % interval from a bootstrap over the
held-out trajectories and a null: the same reader fit on shuffled targets.

Pure numpy / torch / scikit-learn: the trainer hands in tokens, targets and ids.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from condt import mlflow_names as names

TOKENS = ("pre", "post")
READERS = ("linear", "knn", "bucket")
ALPHAS = 10.0 ** np.arange(-6.0, 3.0)  # ridge penalties, in units of the mean Gram eigenvalue
NEIGHBOURS = (5, 10, 20)
FOLDS = 3
BOOTSTRAP = 200
TEST_SHARE = 0.25
# the reader whose fall means the state is gone: non-linear, on the token before LayerNorm and τ
ERASED_READER = ("pre", "knn")
# A reader "fell" when its R² dropped beyond its interval AND by at least this much: with 2,000
# probe steps the intervals are a few thousandths wide, so a drop from 0.98 to 0.95 (measured on
# hopper-medium's ConDT, the state all but whole) is beyond them and still no loss worth a flag.
# 0.1: a tenth of the state's variance no longer read.
MATERIAL_FALL = 0.1
VISIBLE_READER = ("post", "linear")  # the classic linear probe of the GPT's input

Reader = Callable[..., tuple[np.ndarray, int]]


# -- the split --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Split:
    """Rows of a probe sample: `fit` and `test` (held-out) row indices, each held-out row's
    trajectory (`test_groups`, for the bootstrap), each fit row's cross-validation fold, and
    whether the split is by ``trajectory`` or, with a single trajectory, by ``row``."""

    fit: np.ndarray
    test: np.ndarray
    test_groups: np.ndarray
    folds: np.ndarray
    by: str


def _folds_of(groups: np.ndarray, folds: int) -> np.ndarray:
    """A fold id per row, whole groups to a fold (round robin over the groups in first-seen
    order); by row when there are fewer groups than folds."""
    uniq, inverse = np.unique(groups, return_inverse=True)
    if len(uniq) < folds:
        return np.arange(len(groups)) % folds
    return inverse % folds


def trajectory_split(episodes: np.ndarray, rng: np.random.Generator,
                     test_share: float = TEST_SHARE, folds: int = FOLDS) -> Split:
    """Whole trajectories to the held-out part, in a random order, until it holds `test_share`
    of the rows (at least one trajectory, and at least one left to fit on)."""
    episodes = np.asarray(episodes)
    n = len(episodes)
    uniq = rng.permutation(np.unique(episodes))
    if len(uniq) < 2:
        order = rng.permutation(n)
        cut = max(1, int(round((1 - test_share) * n)))
        fit, test = np.sort(order[:cut]), np.sort(order[cut:])
        return Split(fit, test, test, np.arange(len(fit)) % folds, "row")
    sorted_ids, counts = np.unique(episodes, return_counts=True)
    rank = np.empty(len(uniq), dtype=np.int64)  # each trajectory's place in the random order
    rank[np.searchsorted(sorted_ids, uniq)] = np.arange(len(uniq))
    row_rank = rank[np.searchsorted(sorted_ids, episodes)]
    taken = int(np.searchsorted(np.cumsum(counts[np.argsort(rank)]), test_share * n)) + 1
    is_test = row_rank < min(taken, len(uniq) - 1)
    fit, test = np.flatnonzero(~is_test), np.flatnonzero(is_test)
    # fit folds follow the random order too
    return Split(fit, test, episodes[test], _folds_of(row_rank[fit], folds), "trajectory")


# -- R², its interval and its null ---------------------------------------------------------------

def _varying(sst: np.ndarray) -> np.ndarray:
    return sst > 1e-12 * max(1.0, float(np.max(sst, initial=0.0)))


def r2_score(y: np.ndarray, pred: np.ndarray) -> float:
    """scikit-learn's uniform average of 1 - SSE / SST over the target columns that vary; ``nan``
    when none does."""
    y, pred = np.asarray(y, np.float64).reshape(len(y), -1), np.asarray(pred, np.float64).reshape(len(y), -1)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    keep = _varying(sst)
    if not keep.any():
        return float("nan")
    return float((1.0 - ((y - pred) ** 2).sum(0)[keep] / sst[keep]).mean())


def bootstrap_interval(y: np.ndarray, pred: np.ndarray, groups: np.ndarray,
                       rng: np.random.Generator, reps: int = BOOTSTRAP) -> tuple[float, float]:
    """The 95 % percentile interval of R² over `reps` resamples of the held-out groups
    (trajectories) with replacement. Each resample's mean squared error is divided by the whole
    held-out part's variance per column: the interval is the uncertainty of the reader's error
    across trajectories. (A resample's own variance, with few trajectories, can be near zero
    in a column that hardly moves within a trajectory, and throws R² far below 0.)"""
    y, pred = np.asarray(y, np.float64).reshape(len(y), -1), np.asarray(pred, np.float64).reshape(len(y), -1)
    var = y.var(0)
    keep = _varying(var * len(y))
    if not keep.any():
        return float("nan"), float("nan")
    uniq, g = np.unique(groups, return_inverse=True)
    rows, sse = np.zeros(len(uniq)), np.zeros((len(uniq), int(keep.sum())))
    np.add.at(rows, g, 1.0)
    np.add.at(sse, g, (y - pred)[:, keep] ** 2)
    counts = rng.multinomial(len(uniq), np.full(len(uniq), 1.0 / len(uniq)), size=reps).astype(np.float64)
    r2 = 1.0 - ((counts @ sse) / (counts @ rows)[:, None] / var[keep]).mean(1)
    lo, hi = np.percentile(r2, [2.5, 97.5])
    return float(lo), float(hi)


# -- readers: fit on (x, y), predict x_test ------------------------------------------------------

def _t(a: Any) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def _ridge_predictions(x: np.ndarray, y: np.ndarray, x_test: np.ndarray,
                       alphas: Sequence[float]) -> list[np.ndarray]:
    """Ridge predictions of `x_test` for each penalty (relative to the mean eigenvalue of the
    centred Gram matrix), one eigendecomposition for all: of the d x d Gram matrix, or of the
    n x n kernel matrix where there are fewer rows than features (the same fit, exactly). In
    torch, float64: numpy's OpenBLAS took 50x as long for the same 128 x 128 solve on a busy
    2-core machine."""
    xt, yt = _t(x), _t(y)
    mx, my = xt.mean(0), yt.mean(0)
    xf, yf, zt = xt - mx, yt - my, _t(x_test) - mx
    d = xf.shape[1]
    scale = max(float((xf * xf).sum()) / max(d, 1), 1e-12)
    if len(xf) < d:  # w = X^T (X X^T + lam I)^-1 y
        evals, evecs = torch.linalg.eigh(xf @ xf.T)
        left, proj = (zt @ xf.T) @ evecs, evecs.T @ yf
    else:  # w = (X^T X + lam I)^-1 X^T y
        evals, evecs = torch.linalg.eigh(xf.T @ xf)
        left, proj = zt @ evecs, evecs.T @ (xf.T @ yf)
    evals = evals.clamp(min=0)
    return [(left @ (proj / (evals + a * scale)[:, None]) + my).numpy() for a in alphas]


def _cv_choice(fit_predict: Callable[..., list[np.ndarray]], x: np.ndarray, y: np.ndarray,
               folds: np.ndarray, options: int, side: np.ndarray | None = None) -> int:
    """Which of `options` settings predicts the held-out folds best (the sum over target
    columns of SSE / the column's variance). `fit_predict(x_fit, y_fit, x_test, side_fit,
    side_test)` gives one prediction per setting; `side` is a per-row input some readers take
    (the bucket)."""
    var = np.maximum(y.var(0), 1e-12)
    loss = np.zeros(options)
    side = np.zeros(len(x)) if side is None else side
    for f in np.unique(folds):
        out = folds == f
        if out.all() or not out.any():
            continue
        for i, pred in enumerate(fit_predict(x[~out], y[~out], x[out], side[~out], side[out])):
            loss[i] += (((y[out] - pred) ** 2).sum(0) / var).sum()
    return int(np.argmin(loss))


def linear_reader(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, folds: np.ndarray,
                  choice: int | None = None, **_: Any) -> tuple[np.ndarray, int]:
    """Ridge regression, its penalty chosen from `ALPHAS` by cross-validation over `folds` (or
    `choice`, an index into them): (prediction, the penalty's index)."""
    if choice is None:
        choice = _cv_choice(lambda a, b, c, *_: _ridge_predictions(a, b, c, ALPHAS), x, y, folds, len(ALPHAS))
    return _ridge_predictions(x, y, x_test, [ALPHAS[choice]])[0], choice


def _knn_predictions(x: np.ndarray, y: np.ndarray, x_test: np.ndarray,
                     ks: Sequence[int]) -> list[np.ndarray]:
    """Brute-force cosine neighbours in torch (one product and a top-k; scikit-learn's
    `NearestNeighbors(metric="cosine")` finds the same ones, measured 5-20x slower here)."""
    unit = torch.nn.functional.normalize
    k_max = min(max(ks), len(x))
    idx = (unit(_t(x_test), dim=1) @ unit(_t(x), dim=1).T).topk(k_max, dim=1).indices.numpy()
    return [y[idx[:, :min(k, k_max)]].mean(1) for k in ks]


def knn_reader(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, folds: np.ndarray,
               choice: int | None = None, **_: Any) -> tuple[np.ndarray, int]:
    """The mean target of the k nearest fit rows in cosine distance, k chosen from `NEIGHBOURS`
    by cross-validation over `folds` (or `choice`): (prediction, k's index)."""
    if choice is None:
        choice = _cv_choice(lambda a, b, c, *_: _knn_predictions(a, b, c, NEIGHBOURS), x, y, folds,
                            len(NEIGHBOURS))
    return _knn_predictions(x, y, x_test, [NEIGHBOURS[choice]])[0], choice


def _per_bucket_predictions(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, b: np.ndarray,
                            b_test: np.ndarray, alphas: Sequence[float]) -> list[np.ndarray]:
    """A ridge per bucket; held-out rows of a bucket with fewer than 2 fit rows take the
    pooled ridge."""
    preds = _ridge_predictions(x, y, x_test, alphas)
    for bucket in np.unique(b_test):
        rows, own = b_test == bucket, b == bucket
        if own.sum() < 2:
            continue
        for p, q in zip(preds, _ridge_predictions(x[own], y[own], x_test[rows], alphas), strict=True):
            p[rows] = q
    return preds


def bucket_reader(x: np.ndarray, y: np.ndarray, x_test: np.ndarray, folds: np.ndarray,
                  choice: int | None = None, *, buckets: np.ndarray, buckets_test: np.ndarray,
                  **_: Any) -> tuple[np.ndarray, int]:
    """A ridge per return bucket (the reader is told each row's bucket), one penalty for all,
    chosen from `ALPHAS` by cross-validation over `folds` (or `choice`)."""
    if choice is None:
        choice = _cv_choice(lambda a, b, c, sa, sc: _per_bucket_predictions(a, b, c, sa, sc, ALPHAS),
                            x, y, folds, len(ALPHAS), side=buckets)
    return _per_bucket_predictions(x, y, x_test, buckets, buckets_test, [ALPHAS[choice]])[0], choice


READER_FUNCTIONS: dict[str, Reader] = {"linear": linear_reader, "knn": knn_reader,
                                       "bucket": bucket_reader}


# -- one measurement ---------------------------------------------------------------------------

def read_out(reader: str, x: np.ndarray, y: np.ndarray, split: Split, rng: np.random.Generator,
             buckets: np.ndarray | None = None) -> dict[str, float]:
    """One reader's held-out R² of targets `y` from features `x` (rows of one probe sample),
    its 95 % bootstrap interval over held-out trajectories and its null (the same reader, with the
    penalty or k it chose, fit on the fit rows' targets shuffled): {"r2", "lo", "hi", "null"}."""
    fn = READER_FUNCTIONS[reader]
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    kw = {} if buckets is None else {"buckets": buckets[split.fit], "buckets_test": buckets[split.test]}
    xf, yf, xt, yt = x[split.fit], y[split.fit], x[split.test], y[split.test]
    pred, choice = fn(xf, yf, xt, split.folds, **kw)
    lo, hi = bootstrap_interval(yt, pred, split.test_groups, rng)
    null = r2_score(yt, fn(xf, yf[rng.permutation(len(yf))], xt, split.folds, choice, **kw)[0])
    return {"r2": r2_score(yt, pred), "lo": lo, "hi": hi, "null": null}


class StateProbe:
    """The state-information probe of one run.

    A fixed sample of dataset steps (drawn once from `seed`) is split by trajectory
    (`trajectory_split`). `tokens(idx)` gives the steps' tokens: {"pre": (N, h) state tokens
    before τ_t and the LayerNorm, "state": (N, h) as the GPT sees them, "action": (N, h)}
    (`Trainer.step_tokens`); `targets(idx)` the normalised state (image states: pooled frames),
    the scaled return-to-go and the action. `buckets` (each dataset step's return bucket) is
    given where the variant conditions on it, and adds the ``bucket`` reader. `measure()` gives:

    - ``probe/state_r2/<token>_<reader>`` with ``_lo``, ``_hi`` (95 % interval) and ``_null``,
      for tokens ``pre`` and ``post`` and readers ``linear``, ``knn`` (and ``bucket``);
    - ``probe/return_r2``: the return-to-go from the post token, linear;
    - ``probe/action_r2`` (continuous) or ``probe/action_acc`` (discrete): the action from the
      action token, linear.
    """

    def __init__(self, targets: Callable[[np.ndarray], dict[str, np.ndarray]],
                 tokens: Callable[[np.ndarray], dict[str, torch.Tensor]], episodes: np.ndarray,
                 size: int, seed: Any, num_actions: int | None = None,
                 buckets: np.ndarray | None = None) -> None:
        gen = np.random.default_rng(seed)
        num_steps = len(episodes)
        n = min(int(size), num_steps)
        self.idx = np.sort(gen.choice(num_steps, size=n, replace=False))
        self.split = trajectory_split(np.asarray(episodes)[self.idx], gen)
        self._seed = gen.integers(2**32)
        self._targets = targets(self.idx)
        self._tokens = tokens
        self.num_actions = num_actions
        self.buckets = None if buckets is None else np.asarray(buckets)[self.idx]
        self.readers = READERS if buckets is not None else tuple(r for r in READERS if r != "bucket")

    def measure(self) -> dict[str, float]:
        if len(self.split.test) < 2 or len(self.split.fit) < 2 * FOLDS:
            return {}
        rng = np.random.default_rng(self._seed)  # the same resamples and shuffles at every point
        tok = {k: v.detach().to("cpu", torch.float64).numpy() for k, v in self._tokens(self.idx).items()}
        t, out = self._targets, {}
        for token, x in (("pre", tok["pre"]), ("post", tok["state"])):
            for reader in self.readers:
                got = read_out(reader, x, t["state"], self.split, rng,
                               self.buckets if reader == "bucket" else None)
                out.update({names.probe_state(token, reader, stat): v for stat, v in
                            (("", got["r2"]), ("lo", got["lo"]), ("hi", got["hi"]), ("null", got["null"]))})
        fit, test = self.split.fit, self.split.test
        out[names.PROBE_RETURN_R2] = r2_score(
            t["return"][test], linear_reader(tok["state"][fit], t["return"][fit, None], tok["state"][test],
                                             self.split.folds)[0])
        if self.num_actions:
            out[names.PROBE_ACTION_ACC] = _classify(tok["action"], t["action"].astype(np.int64), self.split,
                                                    self.num_actions)
        else:
            out[names.PROBE_ACTION_R2] = r2_score(
                t["action"][test], linear_reader(tok["action"][fit], t["action"][fit], tok["action"][test],
                                                 self.split.folds)[0])
        return out


def _classify(x: np.ndarray, labels: np.ndarray, split: Split, num_classes: int) -> float:
    """Held-out accuracy of a ridge classifier (one-hot targets, argmax), its penalty chosen by
    cross-validation: discrete actions."""
    onehot = np.eye(num_classes)[labels]
    pred, _ = linear_reader(x[split.fit], onehot[split.fit], x[split.test], split.folds)
    return float((pred.argmax(1) == labels[split.test]).mean())


def pooled_frames(frames: np.ndarray, cell: int = 12) -> np.ndarray:
    """(N, C, H, W) uint8 frames -> (N, C·(H/cell)·(W/cell)) means in [0, 1]: what a state probe
    decodes for image states (84×84 → 7×7 per frame), not every pixel."""
    n, c, h, w = frames.shape
    hh, ww = h // cell, w // cell
    x = frames[:, :, : hh * cell, : ww * cell].astype(np.float32) / 255.0
    return x.reshape(n, c, hh, cell, ww, cell).mean(axis=(3, 5)).reshape(n, -1)


# -- a run's probe history in words --------------------------------------------------------------

History = Sequence[tuple[int, float]]


def _points(history: History | None) -> dict[int, float]:
    return {int(s): float(v) for s, v in history or () if v is not None and np.isfinite(v)}


def _reader_course(histories: Mapping[str, History], token: str, reader: str,
                   pretrain_steps: int) -> dict[str, Any] | None:
    """One reader's R² at initialisation, after pre-training and last, and the phase in which it
    fell: beyond its interval (its upper bound below the initial lower bound) and by at least
    `MATERIAL_FALL`, if it did."""
    value = _points(histories.get(names.probe_state(token, reader)))
    if not value or 0 not in value:
        return None
    lo, hi = (_points(histories.get(names.probe_state(token, reader, s))) for s in ("lo", "hi"))
    last = max(value)
    after = value.get(pretrain_steps) if pretrain_steps else None
    course = {"initial": value[0], "after_pretrain": after, "last": value[last], "fell": None}
    if 0 not in lo:
        return course
    for phase, step in (("pretrain", pretrain_steps if after is not None else None), ("training", last)):
        if step and hi.get(step, value[step]) < lo[0] and value[0] - value[step] >= MATERIAL_FALL:
            course["fell"], course["fell_to"] = phase, value[step]
            break
    return course


def state_information_summary(histories: Mapping[str, History], pretrain_steps: int) -> dict[str, Any]:
    """A run's state-probe histories ({metric name: [(step, value)]}) in words.

    ``initial``, ``after_pretrain``, ``last``: the linear read-out of the GPT's input token (the
    classic probe); ``readers``: each reader's course (`_reader_course`); ``lost``: the phase in
    which the state was erased, only where the non-linear reader of the pre-LayerNorm token fell
    beyond its interval and no other reader of that token kept the state (a reader's R² is a
    lower bound on what the token holds: one that keeps it shows it is there); ``hidden``: the
    linear read-out fell but a reader of the pre-LayerNorm token did not (the state is still in
    the token, no longer linearly visible); ``message``: which readers fell and which kept it."""
    readers = {f"{tok}_{rd}": c for tok in TOKENS for rd in READERS
               if (c := _reader_course(histories, tok, rd, pretrain_steps)) is not None}
    visible = readers.get("_".join(VISIBLE_READER)) or {}
    out: dict[str, Any] = {key: visible.get(key) for key in ("initial", "after_pretrain", "last")}
    out.update(readers=readers, lost=None, hidden=False, message=None)
    erased = readers.get("_".join(ERASED_READER))
    fell = [name for name, c in readers.items() if c["fell"]]
    kept = sorted(((c["last"], name) for name, c in readers.items()
                   if name.startswith(f"{ERASED_READER[0]}_") and not c["fell"]), reverse=True)
    if erased and erased["fell"] and not kept:
        phase = "pre-training" if erased["fell"] == "pretrain" else "training"
        out["lost"] = erased["fell"]
        out["message"] = (f"state information lost in {phase}: the non-linear reader of the "
                          f"pre-LayerNorm token fell from {erased['initial']:.2f} to "
                          f"{erased['fell_to']:.2f}, beyond its interval, and no reader of that "
                          f"token kept it (readers that fell: {', '.join(fell)})")
    elif visible.get("fell") and kept:
        best, name = kept[0]
        out["hidden"] = True
        also = (f"; its {ERASED_READER[1]} reader fell from {erased['initial']:.2f} to "
                f"{erased['fell_to']:.2f}" if erased and erased["fell"] else "")
        out["message"] = (f"state hidden, not erased: the linear read-out of the GPT's input fell "
                          f"from {visible['initial']:.2f} to {visible['fell_to']:.2f}, while the "
                          f"{name.split('_', 1)[1]} reader of the pre-LayerNorm token kept {best:.2f} "
                          f"(from {readers[name]['initial']:.2f}){also}")
    return out
