"""The representation probes of Fig. 3 and Fig. 4: which steps to probe, their cosine
similarities within and across return buckets, a 2-D t-SNE and how well the points cluster.

Pure numpy / torch / scikit-learn; the trainer hands in latents and bucket ids. `RunProbes` holds
one run's probe set and makes its ``similarity/*`` metrics and its embedding export. How much of
the state the tokens carry is `condt.state_probe`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from condt import mlflow_names as names


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _spread(candidates: np.ndarray, k: int) -> np.ndarray:
    """Up to `k` of the sorted bucket ids `candidates`, spread evenly over their value range."""
    if candidates.size <= k:
        return candidates
    chosen: list[int] = []
    free = list(candidates)
    for target in np.linspace(candidates[0], candidates[-1], k):
        i = int(np.argmin([abs(c - target) for c in free]))
        chosen.append(free.pop(i))
    return np.sort(np.asarray(chosen, dtype=np.int64))


def _sample_across_buckets(bucket_ids: np.ndarray, num_buckets: int, per_bucket: int,
                           min_count: int, rng: np.random.Generator | int | None) -> np.ndarray:
    ids = np.asarray(bucket_ids).astype(np.int64).ravel()
    uniq, counts = np.unique(ids, return_counts=True)
    candidates = uniq[counts >= min_count]
    if candidates.size == 0:
        raise ValueError(f"no return bucket holds {min_count} or more steps; cannot build a probe")
    gen = _rng(rng)
    picks = []
    for b in _spread(candidates, num_buckets):
        members = np.flatnonzero(ids == b)
        picks.append(np.sort(gen.choice(members, size=min(per_bucket, members.size), replace=False)))
    return np.concatenate(picks)


def make_probe(bucket_ids: np.ndarray, num_probe_buckets: int = 10, per_bucket: int = 32,
               rng: np.random.Generator | int | None = None) -> np.ndarray:
    """A fixed probe set for the cosine-similarity curves (Fig. 3): dataset step indices.

    `bucket_ids` is the return bucket of every dataset step. Among buckets with at least two
    steps (a positive pair needs two), `num_probe_buckets` are chosen spread evenly over the
    occupied bucket range (not the most populous ones), and `per_bucket` distinct steps are drawn
    from each (all of them if fewer). Build it once per run with a seeded `rng` and reuse it at
    every logging step, so the curves track the same samples. Indices come grouped by bucket.
    """
    return _sample_across_buckets(bucket_ids, num_probe_buckets, per_bucket, 2, rng)


def embedding_export_indices(bucket_ids: np.ndarray, num_buckets: int = 10, per_bucket: int = 30,
                             rng: np.random.Generator | int | None = None) -> np.ndarray:
    """Steps for the t-SNE plot (Fig. 4): "ten return bins, with 30 samples per bin", spread over
    the occupied bucket range as in `make_probe`."""
    return _sample_across_buckets(bucket_ids, num_buckets, per_bucket, 1, rng)


def _as_matrix(x: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(N, ...) latents as a float64 (N, d) tensor on the CPU, detached."""
    t = torch.as_tensor(x).detach().to("cpu", torch.float64)
    if t.ndim == 1:
        return t[:, None]
    return t.reshape(t.shape[0], -1) if t.shape[0] else t.reshape(0, int(np.prod(t.shape[1:])))


def similarity_stats(latents: torch.Tensor | np.ndarray,
                     bucket_ids: torch.Tensor | np.ndarray) -> tuple[float, float]:
    """(positive, negative) cosine similarity of a probe set (Fig. 3, paper §5.2).

    positive: mean cosine over ordered pairs of distinct samples in the same bucket (self pairs
    excluded); negative: mean cosine over pairs in different buckets. Both are pooled over pairs.
    ``nan`` where no such pair exists.
    """
    z = _as_matrix(latents)
    b = torch.as_tensor(np.asarray(bucket_ids)).reshape(-1)
    if z.shape[0] != b.shape[0]:
        raise ValueError(f"{z.shape[0]} latents but {b.shape[0]} bucket ids")
    u = torch.nn.functional.normalize(z, dim=1)
    sim = u @ u.T
    same = b[:, None] == b[None, :]
    pos = same & ~torch.eye(len(b), dtype=torch.bool)
    neg = ~same
    positive = sim[pos].mean().item() if pos.any() else float("nan")
    negative = sim[neg].mean().item() if neg.any() else float("nan")
    return float(positive), float(negative)


def tsne_2d(latents: torch.Tensor | np.ndarray, seed: int = 0) -> np.ndarray:
    """2-D t-SNE of the latents (Fig. 4), (N, 2) float64.

    Perplexity is min(30, (N - 1) / 3), at least 1, so small exports work; N < 3 gives zeros.
    Exact gradients up to 1000 points (faster than Barnes-Hut at the export's 300, measured).
    """
    from sklearn.manifold import TSNE

    x = _as_matrix(latents).numpy()
    n = x.shape[0]
    if n < 3:
        return np.zeros((n, 2))
    perplexity = float(max(1.0, min(30.0, (n - 1) / 3.0)))
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", learning_rate="auto",
                method="exact" if n <= 1000 else "barnes_hut", random_state=seed)
    return np.asarray(tsne.fit_transform(x), dtype=np.float64)


def cluster_quality(points: torch.Tensor | np.ndarray, bucket_ids: np.ndarray,
                    metric: str = "euclidean", k: int = 5) -> dict[str, float | None]:
    """How well points cluster by return bucket, a number to print beside Fig. 4.

    ``silhouette``: scikit-learn's silhouette score with the buckets as labels (-1..1; about 0 for
    no clustering); ``knn_purity``: the share of each point's `k` nearest neighbours in its own
    bucket, beside ``chance_purity``, the same share for randomly shuffled labels. Use
    ``metric="cosine"`` on raw latents and ``"euclidean"`` on t-SNE coordinates. ``None`` when the
    labels make a score undefined (one bucket, or every point its own bucket).
    """
    from sklearn.metrics import pairwise_distances, silhouette_score

    x = _as_matrix(points).numpy()
    labels = np.asarray(bucket_ids).ravel()
    n, n_labels = len(labels), len(np.unique(labels))
    out: dict[str, float | None] = {"silhouette": None, "knn_purity": None, "chance_purity": None}
    if not 2 <= n_labels <= n - 1:
        return out
    out["silhouette"] = float(silhouette_score(x, labels, metric=metric))
    d = pairwise_distances(x, metric=metric)
    np.fill_diagonal(d, np.inf)
    k = max(1, min(k, n - 1))
    neighbours = np.argsort(d, axis=1)[:, :k]
    out["knn_purity"] = float((labels[neighbours] == labels[:, None]).mean())
    _, counts = np.unique(labels, return_counts=True)
    out["chance_purity"] = float((counts * (counts - 1)).sum() / (n * (n - 1)))
    return out


class RunProbes:
    """One run's fixed probe set across return buckets (Fig. 3) and its embedding export (Fig. 4).

    `latents(idx)` gives the model's state-action latents of dataset steps `idx` (the trainer's
    `Trainer.latents`). The probe set is drawn once from `probe_seed` and reused at every logging
    step, so the curves follow the same samples; the export draws from `export_seed` each time,
    so a resumed run exports the same steps.
    """

    def __init__(self, bucket_ids: Callable[[int], np.ndarray],
                 latents: Callable[[np.ndarray], torch.Tensor], *, num_buckets: int, per_bucket: int,
                 probe_seed: Any, export_seed: Any, tsne_seed: int) -> None:
        self._bucket_ids, self._latents = bucket_ids, latents
        ids = bucket_ids(num_buckets)
        self.idx = make_probe(ids, num_buckets, per_bucket, np.random.default_rng(probe_seed))
        self.buckets = ids[self.idx]
        self._export_seed, self._tsne_seed = export_seed, tsne_seed

    def similarity(self) -> dict[str, float]:
        pos, neg = similarity_stats(self._latents(self.idx), self.buckets)
        return {names.SIMILARITY_POSITIVE: float(pos), names.SIMILARITY_NEGATIVE: float(neg)}

    def export(self) -> dict[str, Any]:
        """Fig. 4: 10 buckets x 30 state-action latents, their bucket ids and a 2-D t-SNE."""
        ids = self._bucket_ids(10)
        idx = embedding_export_indices(ids, 10, 30, np.random.default_rng(self._export_seed))
        z = self._latents(idx).numpy()
        xy = tsne_2d(z, seed=self._tsne_seed)
        return {"buckets": ids[idx].tolist(), "x": xy[:, 0].tolist(), "y": xy[:, 1].tolist(),
                "latent_dim": int(z.shape[1]), "quality": cluster_quality(z, ids[idx], metric="cosine")}
