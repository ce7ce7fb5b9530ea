"""The vectorised samplers against hand-computed windows (DT's `get_batch`, Alg. 2, and the
reference code's trajectory windows, docs/fidelity.md item 1)."""

from __future__ import annotations

import numpy as np

from condt.buckets import assign_buckets, bucket_edges
from condt.data.samplers import (
    DTBatchSampler,
    ReturnBucketSampler,
    TrajectoryWindowSampler,
    dataset_buckets,
    trajectory_weights,
)
from condt.data.trajectories import OfflineDataset


def toy_dataset() -> OfflineDataset:
    lengths = np.array([3, 7, 25])
    n = lengths.sum()
    obs = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    acts = np.tile(np.arange(n, dtype=np.float32)[:, None], (1, 3))
    rew = np.ones(n, dtype=np.float32)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return OfflineDataset("hopper-medium", "Hopper-v5", obs, acts, rew, starts, lengths, source="test")


def test_rtg_and_timesteps_match_hand_computation():
    ds = toy_dataset()
    assert ds.returns_to_go[:3].tolist() == [3, 2, 1]
    assert ds.returns_to_go[3:10].tolist() == [7, 6, 5, 4, 3, 2, 1]
    assert ds.timesteps[3:6].tolist() == [0, 1, 2]
    assert ds.episode_returns.tolist() == [3, 7, 25]


def test_dt_batch_windows_are_left_padded_slices_of_one_episode():
    ds = toy_dataset()
    K = 10
    s = DTBatchSampler(ds, K, batch_size=256, rtg_scale=2.0, max_ep_len=1000, seed=1)
    b = s.sample()
    assert b.states.shape == (256, K, 2) and b.actions.shape == (256, K, 3)
    acts = b.actions[..., 0].numpy()
    mask = b.mask.numpy()
    for i in range(256):
        real = acts[i][mask[i]]
        assert mask[i, -1] and (np.diff(mask[i].astype(int)) >= 0).all()  # padding on the left only
        assert np.all(np.diff(real) == 1)  # consecutive steps
        ep = ds.episode_index[int(real[0])]
        assert ds.episode_index[int(real[-1])] == ep  # never crosses an episode end
        t = ds.timesteps[real.astype(int)]
        assert np.array_equal(b.timesteps[i][mask[i]].numpy(), t)
        np.testing.assert_allclose(b.returns_to_go[i][mask[i]].numpy(),
                                   ds.returns_to_go[real.astype(int)] / 2.0)
        assert (b.states[i][~mask[i]] == 0).all()


def test_length_weighted_sampling_follows_episode_lengths():
    ds = toy_dataset()
    p = trajectory_weights(ds, np.arange(3), "length")
    np.testing.assert_allclose(p, [3 / 35, 7 / 35, 25 / 35])
    s = DTBatchSampler(ds, 5, batch_size=20000, rtg_scale=1.0, max_ep_len=1000, seed=0)
    b = s.sample()
    last = b.actions[:, -1, 0].numpy().astype(int)
    freq = np.bincount(ds.episode_index[last], minlength=3) / len(last)
    np.testing.assert_allclose(freq, p, atol=0.02)


def test_min_trajectory_length_drops_short_episodes():
    ds = toy_dataset()
    s = DTBatchSampler(ds, 5, batch_size=500, rtg_scale=1.0, max_ep_len=1000, min_trajectory_length=4)
    last = s.sample().actions[:, -1, 0].numpy().astype(int)
    assert 0 not in set(ds.episode_index[last])


def test_bucket_sampler_draws_distinct_buckets_and_distinct_pairs():
    ds = toy_dataset()
    edges, ids = dataset_buckets(ds, 8)
    s = ReturnBucketSampler(ds, ids, batch_size=6, rtg_scale=1.0, samples_per_class=2, seed=3)
    for _ in range(20):
        cb = s.sample()
        assert cb.states.shape == (6, 2, 2)
        assert len(set(cb.labels.tolist())) == 6  # distinct buckets
        idx = cb.actions[..., 0].numpy().astype(int)
        assert (idx[:, 0] != idx[:, 1]).all()  # anchor and positive are different steps
        assert (ids[idx] == cb.labels.numpy()[:, None]).all()  # both from the labelled bucket


def test_window_sampler_classes_are_windows_of_one_trajectory():
    ds = toy_dataset()
    s = TrajectoryWindowSampler(ds, window=5, batch_size=64, rtg_scale=1.0, samples_per_class=3,
                                include_padding=False, seed=0)
    cb = s.sample()
    idx = cb.actions[..., 0].numpy().astype(int)
    for row in idx:
        assert len(set(ds.episode_index[row])) == 1
        assert row.max() - row.min() < 5


def test_equal_width_and_quantile_buckets():
    v = np.array([0.0, 1.0, 2.0, 3.0, 10.0])
    e = bucket_edges(v, 5)
    np.testing.assert_allclose(e, [0, 2, 4, 6, 8, 10])
    assert assign_buckets(v, e).tolist() == [0, 0, 1, 1, 4]
    assert assign_buckets(np.array([-5.0, 50.0]), e).tolist() == [0, 4]  # clamped
    q = bucket_edges(v, 2, "quantile")
    assert assign_buckets(v, q).tolist() == [0, 0, 1, 1, 1]
