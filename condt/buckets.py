"""Return buckets b_k (paper §3, "split [g_min, g_max] into L distinct return buckets").

One function pair, used by DT+Rot (which rotation a token gets) and by the contrastive samplers
(which tuples are positives). Buckets are 0-based here; values outside the edges are clamped to
the first/last bucket, as the reference code does for negative rtg and rtg above the target.
"""

from __future__ import annotations

import numpy as np


def bucket_edges(values: np.ndarray | None, num_buckets: int, scheme: str = "equal_width",
                 low: float | None = None, high: float | None = None) -> np.ndarray:
    """Edges (num_buckets + 1,) float64.

    ``equal_width``: L equal-width buckets over [low, high] (default: the range of `values`).
    ``quantile``: edges at the quantiles of `values`, so buckets hold about equal counts.
    """
    if num_buckets < 1:
        raise ValueError("num_buckets must be >= 1")
    if scheme == "equal_width":
        if low is None or high is None:
            if values is None or len(values) == 0:
                raise ValueError("equal_width buckets need values or both low and high")
            v = np.asarray(values, dtype=np.float64)
            low = float(v.min()) if low is None else low
            high = float(v.max()) if high is None else high
        if high <= low:
            high = low + 1.0
        return np.linspace(low, high, num_buckets + 1)
    if scheme == "quantile":
        if values is None or len(values) == 0:
            raise ValueError("quantile buckets need values")
        q = np.quantile(np.asarray(values, dtype=np.float64), np.linspace(0.0, 1.0, num_buckets + 1))
        return np.maximum.accumulate(q)
    raise ValueError(f"unknown bucket scheme '{scheme}' (use 'equal_width' or 'quantile')")


def assign_buckets(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bucket id in [0, L-1] for each value (right-open buckets, the last one closed)."""
    num_buckets = len(edges) - 1
    ids = np.searchsorted(edges, np.asarray(values, dtype=np.float64), side="right") - 1
    return np.clip(ids, 0, num_buckets - 1).astype(np.int64)


def bucket_midpoints(edges: np.ndarray) -> np.ndarray:
    return 0.5 * (edges[:-1] + edges[1:])
