"""μ ± SE and Welch's t-test: the one home of the project's statistics over seeds.

Pure numpy / scipy. ``None`` and non-finite values are dropped everywhere.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from typing import Literal

import numpy as np

View = Literal["last", "best", "avg_last_3"]
Score = Literal["return", "normalized"]
VIEWS: tuple[str, ...] = ("last", "best", "avg_last_3")


def _finite(values: Iterable[float | None]) -> np.ndarray:
    arr = np.asarray([float(v) for v in values if v is not None], dtype=np.float64)
    return arr[np.isfinite(arr)]


def mean_se(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    """(mean, SE, n) with SE = sample std (ddof=1) / sqrt(n), as the paper's mu +- SE.

    ``None`` and non-finite values are dropped. n = 0 gives (None, None, 0); n = 1 gives
    (value, None, 1): one seed has no spread to estimate, so the SE is undefined, not 0.
    """
    x = _finite(values)
    n = int(x.size)
    if n == 0:
        return None, None, 0
    mean = float(x.mean())
    if n == 1:
        return mean, None, 1
    return mean, float(x.std(ddof=1) / math.sqrt(n)), n


def welch_t_test(a: Iterable[float | None], b: Iterable[float | None],
                 alternative: Literal["two-sided", "greater", "less"] = "two-sided") -> float | None:
    """p-value of Welch's unequal-variance t-test of `a` against `b` (scipy ``ttest_ind``).

    ``alternative="greater"`` tests mean(a) > mean(b). ``None`` when either side has fewer than
    two values, or when both sides have zero variance (the t statistic is undefined).
    """
    x, y = _finite(a), _finite(b)
    if x.size < 2 or y.size < 2:
        return None
    if np.ptp(x) == 0 and np.ptp(y) == 0:
        return None
    from scipy import stats  # here: scipy.stats takes 1.6 s to import, and the API starts without it

    with warnings.catch_warnings():  # one constant side is fine for Welch; scipy warns anyway
        warnings.simplefilter("ignore", RuntimeWarning)
        p = stats.ttest_ind(x, y, equal_var=False, alternative=alternative).pvalue
    return None if not np.isfinite(p) else float(p)


def one_sided(p_two_sided: float | None, diff: float) -> float | None:
    """p of H1: diff > 0, from a two-sided t-test p (the t distribution is symmetric)."""
    if p_two_sided is None:
        return None
    return p_two_sided / 2.0 if diff > 0 else 1.0 - p_two_sided / 2.0


def select_eval(history: Sequence[float | None], view: View = "last") -> float | None:
    """One training seed's score from its per-evaluation values (in evaluation order).

    ``last``: the final evaluation; ``best``: the maximum over evaluations (optimistic: it selects
    on the test metric); ``avg_last_3``: the mean of the last three (fewer if fewer exist).
    ``None`` for a run with no finite evaluation yet. Cells aggregate these across seeds.
    """
    if view not in VIEWS:
        raise ValueError(f"unknown view '{view}'; use one of: {', '.join(VIEWS)}")
    x = _finite(history)
    if x.size == 0:
        return None
    if view == "last":
        return float(x[-1])
    if view == "best":
        return float(x.max())
    return float(x[-3:].mean())
