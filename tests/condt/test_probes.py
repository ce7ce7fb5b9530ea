"""condt/probes.py: the Fig. 3 similarity probe and the Fig. 4 t-SNE export."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from condt import probes as A
from condt import state_probe


def test_similarity_stats_equals_a_loop():
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(23, 6, generator=gen)
    b = np.array([0, 0, 1, 2, 2, 2, 3] * 3 + [1, 5])
    pos, neg = [], []
    for i in range(len(z)):
        for j in range(len(z)):
            if i == j:
                continue
            cos = float(torch.dot(z[i], z[j]) / (z[i].norm() * z[j].norm()))
            (pos if b[i] == b[j] else neg).append(cos)
    positive, negative = A.similarity_stats(z, b)
    assert positive == pytest.approx(np.mean(pos)) and negative == pytest.approx(np.mean(neg))


def _clusters(n_buckets=5, per=30, dim=16, noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    centres = np.linalg.qr(rng.normal(size=(dim, dim)))[0][:n_buckets] * 3.0
    labels = np.repeat(np.arange(n_buckets), per)
    return centres[labels] + noise * rng.normal(size=(len(labels), dim)), labels


def test_separated_clusters_give_high_positive_and_silhouette():
    x, labels = _clusters()
    positive, negative = A.similarity_stats(torch.as_tensor(x, dtype=torch.float32), labels)
    assert positive > 0.95 and abs(negative) < 0.1
    quality = A.cluster_quality(x, labels, metric="cosine")
    assert quality["silhouette"] > 0.9 and quality["knn_purity"] == 1.0
    assert quality["chance_purity"] == pytest.approx((5 * 30 * 29) / (150 * 149))
    mixed = A.cluster_quality(np.random.default_rng(1).normal(size=x.shape), labels)
    assert abs(mixed["silhouette"]) < 0.1
    assert A.cluster_quality(x, np.zeros(len(x)))["silhouette"] is None


def test_tsne_2d_is_finite_and_keeps_clusters():
    x, labels = _clusters(n_buckets=6, per=20)
    points = A.tsne_2d(x, seed=0)
    assert points.shape == (120, 2) and np.isfinite(points).all()
    assert A.cluster_quality(points, labels)["silhouette"] > 0.5
    for n in (1, 2, 5):
        small = A.tsne_2d(np.random.default_rng(0).normal(size=(n, 4)), seed=0)
        assert small.shape == (n, 2) and np.isfinite(small).all()


def test_make_probe_is_fixed_spread_and_skips_singletons():
    bucket_ids = np.concatenate([np.full(100, b) for b in range(0, 40)] + [np.array([127])])
    probe = A.make_probe(bucket_ids, num_probe_buckets=10, per_bucket=32, rng=7)
    assert np.array_equal(probe, A.make_probe(bucket_ids, 10, 32, rng=np.random.default_rng(7)))
    chosen = np.unique(bucket_ids[probe])
    assert len(probe) == 320 and len(set(probe.tolist())) == 320
    assert len(chosen) == 10 and chosen[0] == 0 and chosen[-1] == 39  # 127 has one step only
    assert np.all(np.diff(chosen) >= 3)  # spread, not the ten lowest buckets
    few = A.make_probe(np.array([3, 3, 3, 9, 9]), rng=0)
    assert sorted(few.tolist()) == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="no return bucket"):
        A.make_probe(np.arange(5), rng=0)


def test_embedding_export_is_ten_buckets_of_thirty():
    bucket_ids = np.random.default_rng(0).integers(0, 128, size=20_000)
    idx = A.embedding_export_indices(bucket_ids, rng=0)
    assert len(idx) == 300
    assert np.array_equal(np.unique(bucket_ids[idx], return_counts=True)[1], np.full(10, 30))


def test_pooled_frames_average_cells():
    frames = np.zeros((2, 4, 84, 84), dtype=np.uint8)
    frames[1, 0, :12, :12] = 255
    out = state_probe.pooled_frames(frames)
    assert out.shape == (2, 4 * 7 * 7) and out[0].max() == 0 and out[1, 0] == pytest.approx(1.0)
    assert out[1, 1:].max() == 0

