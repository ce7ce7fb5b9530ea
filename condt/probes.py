"""The representation probes of Fig. 3 and Fig. 4: which steps to probe, their cosine
similarities within and across return buckets, a 2-D t-SNE and how well the points cluster.

Pure numpy / torch / scikit-learn; the trainer hands in latents and bucket ids. `RunProbes` holds
one run's probe set and makes its ``similarity/*`` metrics and its embedding export.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch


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
        return {"similarity/positive": float(pos), "similarity/negative": float(neg)}

    def export(self) -> dict[str, Any]:
        """Fig. 4: 10 buckets x 30 state-action latents, their bucket ids and a 2-D t-SNE."""
        ids = self._bucket_ids(10)
        idx = embedding_export_indices(ids, 10, 30, np.random.default_rng(self._export_seed))
        z = self._latents(idx).numpy()
        xy = tsne_2d(z, seed=self._tsne_seed)
        return {"buckets": ids[idx].tolist(), "x": xy[:, 0].tolist(), "y": xy[:, 1].tolist(),
                "latent_dim": int(z.shape[1]), "quality": cluster_quality(z, ids[idx], metric="cosine")}


# -- how much of the state the tokens carry ---------------------------------------------------

def _ridge_fit(x_fit: torch.Tensor, y_fit: torch.Tensor, alpha: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(weights, feature means, target means) of a ridge regression on centred data; the penalty
    is `alpha` times the mean eigenvalue of the feature Gram matrix (scale-free). In torch, float64:
    numpy's OpenBLAS took 50x as long for the same 128 x 128 solve on a busy 2-core machine."""
    mx, my = x_fit.mean(0), y_fit.mean(0)
    xf = x_fit - mx
    gram = xf.T @ xf
    lam = alpha * max(float(torch.trace(gram)) / max(gram.shape[0], 1), 1e-12)
    eye = torch.eye(gram.shape[0], dtype=gram.dtype)
    return torch.linalg.solve(gram + lam * eye, xf.T @ (y_fit - my)), mx, my


def _f64(a: Any) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=np.float64))


def ridge_r2(x_fit: np.ndarray, y_fit: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
             alpha: float = 1e-3) -> float:
    """Held-out R² of a ridge regression from features x to targets y (both (N, d)).

    The features and targets are centred with the fit half's means; the penalty is `alpha` times
    the mean eigenvalue of the fit half's feature covariance (scale-free). R² is scikit-learn's
    uniform average over target columns (1 - SSE / SST of the held-out half about its own mean),
    over the columns that vary in the held-out half; ``nan`` when none does. A constant or random
    feature set scores about 0, a perfect linear code 1; it can go below 0.
    """
    y_fit, y_test = _f64(y_fit), _f64(y_test)
    if y_fit.ndim == 1:
        y_fit, y_test = y_fit[:, None], y_test[:, None]
    w, mx, my = _ridge_fit(_f64(x_fit), y_fit, alpha)
    pred = (_f64(x_test) - mx) @ w + my
    sst = ((y_test - y_test.mean(0)) ** 2).sum(0)
    keep = sst > 1e-12 * max(1.0, float(sst.max()))
    if not bool(keep.any()):
        return float("nan")
    sse = ((y_test - pred) ** 2).sum(0)
    return float((1.0 - sse[keep] / sst[keep]).mean())


def probe_accuracy(x_fit: np.ndarray, labels_fit: np.ndarray, x_test: np.ndarray,
                   labels_test: np.ndarray, num_classes: int, alpha: float = 1e-3) -> float:
    """Held-out accuracy of a ridge classifier (one-hot targets, argmax): discrete actions."""
    onehot = torch.eye(num_classes, dtype=torch.float64)[torch.as_tensor(np.asarray(labels_fit))]
    w, mx, my = _ridge_fit(_f64(x_fit), onehot, alpha)
    pred = ((_f64(x_test) - mx) @ w + my).argmax(1).numpy()
    return float((pred == np.asarray(labels_test)).mean())


def pooled_frames(frames: np.ndarray, cell: int = 12) -> np.ndarray:
    """(N, C, H, W) uint8 frames -> (N, C·(H/cell)·(W/cell)) means in [0, 1]: what a state probe
    decodes for image states (84×84 → 7×7 per frame), not every pixel."""
    n, c, h, w = frames.shape
    hh, ww = h // cell, w // cell
    x = frames[:, :, : hh * cell, : ww * cell].astype(np.float32) / 255.0
    return x.reshape(n, c, hh, cell, ww, cell).mean(axis=(3, 5)).reshape(n, -1)


# a run "lost" its state information where the probe's R² fell below this share of its value at
# initialisation (the random embedding, which carries the state linearly)
LOST_SHARE = 0.5


class StateProbe:
    """The state-information probe: how much of the state (and of the action, where a token
    carries it) a linear read-out recovers from the tokens the transformer sees.

    A fixed sample of dataset steps (drawn once from `seed`) is split 3:1 into a fit and a
    held-out part. `tokens(idx)` gives each step's input tokens as the GPT sees them
    ({"state": (N, h), "action": (N, h)}: `Trainer.step_tokens`); `measure()` fits a ridge
    regression on the fit part and reports, on the held-out part:

    - ``probe/state_r2``: the normalised state decoded from the state token (image states: the
      frames pooled to 7×7 cells);
    - ``probe/return_r2``: the scaled return-to-go decoded from the state token (what the product
      variants write into it instead);
    - ``probe/action_r2`` (continuous) or ``probe/action_acc`` (discrete): the action from the
      action token.
    """

    def __init__(self, targets: Callable[[np.ndarray], dict[str, np.ndarray]],
                 tokens: Callable[[np.ndarray], dict[str, torch.Tensor]], num_steps: int,
                 size: int, seed: Any, num_actions: int | None = None) -> None:
        gen = np.random.default_rng(seed)
        n = min(int(size), int(num_steps))
        self.idx = np.sort(gen.choice(num_steps, size=n, replace=False))
        order = gen.permutation(n)
        cut = max(1, (3 * n) // 4)
        self.fit, self.test = order[:cut], order[cut:]
        self._targets = targets(self.idx)
        self._tokens = tokens
        self.num_actions = num_actions

    def _r2(self, x: np.ndarray, y: np.ndarray) -> float:
        return ridge_r2(x[self.fit], y[self.fit], x[self.test], y[self.test])

    def measure(self) -> dict[str, float]:
        if len(self.test) < 2:
            return {}
        tok = {k: v.detach().to("cpu", torch.float64) for k, v in self._tokens(self.idx).items()}
        t = self._targets
        out = {"probe/state_r2": self._r2(tok["state"], t["state"]),
               "probe/return_r2": self._r2(tok["state"], t["return"][:, None])}
        if self.num_actions:
            a = t["action"].astype(np.int64)
            out["probe/action_acc"] = probe_accuracy(tok["action"][self.fit], a[self.fit],
                                                     tok["action"][self.test], a[self.test],
                                                     self.num_actions)
        else:
            out["probe/action_r2"] = self._r2(tok["action"], t["action"])
        return out


def state_information_summary(history: list[tuple[int, float]], pretrain_steps: int) -> dict[str, Any]:
    """A run's ``probe/state_r2`` history [(step, r2)] in words: the value at initialisation,
    after pre-training (when the run pre-trained) and last, and a flag where the run lost most of
    its initial state information (below `LOST_SHARE` of it), and in which phase."""
    pts = sorted((int(s), float(v)) for s, v in history if v is not None and np.isfinite(v))
    out: dict[str, Any] = {"initial": None, "after_pretrain": None, "last": None, "lost": None,
                           "message": None}
    if not pts:
        return out
    init = pts[0][1] if pts[0][0] == 0 else None
    after = next((v for s, v in pts if s == pretrain_steps), None) if pretrain_steps else None
    last = pts[-1][1]
    out.update(initial=init, after_pretrain=after, last=last)
    if init is None or init <= 0:
        return out
    floor = LOST_SHARE * init
    if after is not None and after < floor:
        out["lost"] = "pretrain"
        out["message"] = (f"state information lost in pre-training (state R² {init:.2f} at "
                          f"initialisation → {after:.2f} after pre-training, last {last:.2f})")
    elif last < floor:
        out["lost"] = "training"
        out["message"] = (f"state information lost in training (state R² {init:.2f} at "
                          f"initialisation → {last:.2f})")
    return out
