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


# -- the device samplers (condt.data.device_samplers), run here on CPU tensors ----------------------
def frames_dataset() -> OfflineDataset:
    """Frame stacks (uint8 4x4 frames, stacks of 4) and discrete actions: the Atari layout."""
    lengths = np.array([2, 9, 30])
    n = int(lengths.sum())
    obs = (np.arange(n * 16) % 251).astype(np.uint8).reshape(n, 4, 4)
    acts = np.arange(n, dtype=np.int64) % 5
    rew = (np.arange(n) % 3).astype(np.float32)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return OfflineDataset("breakout", "Breakout", obs, acts, rew, starts, lengths, source="test",
                          frame_stack=4, metadata={"num_actions": 5})


def _device(host, ds, seed=7, max_ep_len=1000, bucket_ids=None):
    import torch

    from condt.data.device_samplers import DeviceTables, on_device

    tables = DeviceTables(ds, host.states, host.rtg_scale, max_ep_len, torch.device("cpu"), bucket_ids)
    return on_device(host, tables, seed)


def _same(a, b) -> None:
    import dataclasses

    import torch

    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is None and y is None, f.name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape, (f.name, x.dtype, y.dtype, x.shape, y.shape)
        assert torch.equal(x, y), f.name


def _as_torch(draws):
    import torch

    return tuple(torch.from_numpy(np.asarray(d)) for d in draws)


def test_a_device_batch_holds_the_host_batchs_values_bit_for_bit_given_the_same_draws():
    vec, img = toy_dataset(), frames_dataset()
    for ds in (vec, img):
        _, ids = dataset_buckets(ds, 8)
        dt = DTBatchSampler(ds, 6, batch_size=64, rtg_scale=3.0, max_ep_len=8, bucket_ids=ids, seed=2)
        dev = _device(dt, ds, max_ep_len=8, bucket_ids=ids)
        for _ in range(5):
            draws = dt.draw()
            _same(dt.batch(*draws), dev.batch(*_as_torch(draws)))
        rb = ReturnBucketSampler(ds, ids, batch_size=4, rtg_scale=3.0, samples_per_class=3, seed=2)
        dev = _device(rb, ds)
        for _ in range(5):
            draws = rb.draw()
            _same(rb.batch(*draws), dev.batch(*_as_torch(draws)))
        for padding in (True, False):  # padded positions: masked whether the batch has any or not
            tw = TrajectoryWindowSampler(ds, window=8, batch_size=16, rtg_scale=3.0, samples_per_class=3,
                                         include_padding=padding, seed=2)
            dev = _device(tw, ds)
            for _ in range(5):
                draws = tw.draw()
                _same(tw.batch(*draws), dev.batch(*_as_torch(draws)))


def _tv(a: np.ndarray, b: np.ndarray) -> float:
    """Total variation distance between two histograms."""
    return 0.5 * float(np.abs(a / a.sum() - b / b.sum()).sum())


def test_the_device_dt_sampler_draws_episodes_and_starts_from_the_host_samplers_distribution():
    ds = toy_dataset()
    host = DTBatchSampler(ds, 5, batch_size=40_000, rtg_scale=1.0, max_ep_len=1000, seed=0)
    dev = _device(host, ds)
    (ep_h, si_h), (ep_d, si_d) = host.draw(), dev.draw()
    ep_d, si_d = ep_d.numpy(), si_d.numpy()
    np.testing.assert_allclose(np.bincount(ep_d, minlength=3) / len(ep_d), host.p, atol=0.01)
    for e in range(3):  # the window's end: uniform over the episode's steps, as the host's
        T = ds.episode_lengths[e]
        h, d = np.bincount(si_h[ep_h == e], minlength=T), np.bincount(si_d[ep_d == e], minlength=T)
        assert len(d) == T and _tv(h, d) < 0.05, (e, h, d)
    assert dev.sample().states.shape == host.sample().states.shape
    # weighted by return instead: the same weights reach the device sampler
    by_return = DTBatchSampler(ds, 5, batch_size=40_000, rtg_scale=1.0, max_ep_len=1000,
                               sampling="return", min_trajectory_length=4, seed=0)
    ep = _device(by_return, ds).draw()[0].numpy()
    np.testing.assert_allclose(np.bincount(ep, minlength=3)[by_return.keep] / len(ep), by_return.p,
                               atol=0.01)


def test_the_device_bucket_sampler_draws_distinct_buckets_and_members_as_the_host_does():
    ds = toy_dataset()
    _, ids = dataset_buckets(ds, 8)
    host = ReturnBucketSampler(ds, ids, batch_size=5, rtg_scale=1.0, samples_per_class=3, seed=0)
    dev = _device(host, ds)
    n_buckets, draws = len(host.bucket), 2000
    seen, second = {}, {}
    for name, sampler in (("host", host), ("device", dev)):
        pairs = [tuple(np.asarray(x) for x in sampler.draw()) for _ in range(draws)]
        choice, picks = np.stack([c for c, _ in pairs]), np.stack([p for _, p in pairs])
        assert (np.diff(np.sort(choice, axis=1), axis=1) > 0).all()  # distinct buckets
        assert (np.diff(np.sort(picks, axis=2), axis=2) > 0).all()  # distinct members
        assert (picks >= 0).all() and (picks < host.count[choice][..., None]).all()
        seen[name] = np.bincount(choice.ravel(), minlength=n_buckets)
        second[name] = np.bincount(picks[choice == 0][:, 1], minlength=host.count[0])
        cb = sampler.sample()
        assert (ids[cb.actions[..., 0].numpy().astype(int)] == cb.labels.numpy()[:, None]).all()
    np.testing.assert_allclose(seen["device"] / draws, host.B / n_buckets, atol=0.04)
    assert _tv(seen["host"], seen["device"]) < 0.03
    assert _tv(second["host"], second["device"]) < 0.12  # bucket 0's second member, when drawn


def test_the_device_window_sampler_draws_windows_of_one_trajectory_as_the_host_does():
    ds = toy_dataset()
    for padding in (False, True):
        host = TrajectoryWindowSampler(ds, window=5, batch_size=20_000, rtg_scale=1.0, samples_per_class=3,
                                       include_padding=padding, seed=0)
        dev = _device(host, ds)
        (ep_h, si_h, pos_h), (ep_d, si_d, pos_d) = host.draw(), (x.numpy() for x in dev.draw())
        assert _tv(np.bincount(ep_h, minlength=3), np.bincount(ep_d, minlength=3)) < 0.02
        assert _tv(np.bincount(si_h, minlength=25), np.bincount(si_d, minlength=25)) < 0.03
        assert _tv(np.bincount(pos_h.ravel(), minlength=5), np.bincount(pos_d.ravel(), minlength=5)) < 0.02
        cb = dev.sample()
        if not padding:
            idx = cb.actions[..., 0].numpy().astype(int)
            assert all(len(set(ds.episode_index[row])) == 1 and row.max() - row.min() < 5 for row in idx)
        else:  # padded positions: state 0, action -10, rtg 0, as the reference code pads
            pad = (cb.actions == -10.0).all(-1)
            assert pad.any() and (cb.states[pad] == 0).all() and (cb.returns_to_go[pad] == 0).all()


def test_a_device_samplers_generator_state_restores_its_draws_and_refuses_a_host_state():
    ds = toy_dataset()
    host = DTBatchSampler(ds, 5, batch_size=32, rtg_scale=1.0, max_ep_len=1000, seed=0)
    dev = _device(host, ds)
    dev.sample()
    state = dev.rng_state()
    a = dev.sample()
    assert dev.set_rng_state(state)
    _same(a, dev.sample())
    assert not dev.set_rng_state(host.rng_state()) and not host.set_rng_state(state)
