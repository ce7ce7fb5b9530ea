"""SAC behaviour policies: the numpy actor is SB3's, export chooses by D4RL's levels, datasets are
made from the stored file deterministically and without a learner."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from condt.data import store
from condt.data.generators import behaviour
from condt.data.generators.ars import RolloutPool
from condt.data.registry import get_spec

HOPPER = gym.make("Hopper-v5")
LOW, HIGH = HOPPER.action_space.low, HOPPER.action_space.high


def _sb3_sac(seed: int = 0):
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", gym.make("Hopper-v5"), seed=seed, device="cpu", learning_starts=10)


def test_the_numpy_actor_is_sb3s_actor():
    pytest.importorskip("stable_baselines3")
    import torch

    from condt.data.generators.sac import actor_arrays

    model = _sb3_sac()
    actor = behaviour.SACActor.from_arrays(actor_arrays(model), "", LOW, HIGH)
    obs = np.stack([HOPPER.reset(seed=s)[0] for s in range(8)]).astype(np.float32)
    want, _ = model.predict(obs, deterministic=True)
    actor.deterministic = True
    np.testing.assert_allclose(actor.act(obs, np.arange(8), None), want, atol=1e-5)
    # the sampled action: SB3's mean and log-std through the same tanh-Gaussian
    with torch.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(torch.as_tensor(obs))
    actor.deterministic = False
    rngs = [np.random.default_rng(i) for i in range(8)]
    eps = np.stack([np.random.default_rng(i).standard_normal(3) for i in range(8)])
    expect = np.tanh(mean.numpy() + np.exp(log_std.numpy()) * eps)
    np.testing.assert_allclose(actor.act(obs, np.arange(8), rngs), expect, atol=1e-5)


def test_medium_is_the_in_band_snapshot_whose_history_is_nearest_d4rls_replay():
    history = [{"step": s, "return": r} for s, r in
               [(5, 10.0), (15, 100.0), (25, 1000.0), (35, 1000.0), (45, 3000.0)]]
    # 20 and 40 are in the band of 1000 ± 10 %; their histories' means: 55 and 527.5
    checked = [[20, 950.0], [30, 1300.0], [40, 1080.0]]
    step, ret, in_band = behaviour.choose_medium(checked, history, 1000.0, 500.0)
    assert (step, ret, in_band) == (40, 1080.0, True)
    assert [c[2] for c in checked] == [55.0, 370.0, 527.5]
    step, _, _ = behaviour.choose_medium([[20, 950.0], [40, 1080.0]], history, 1000.0, 60.0)
    assert step == 20
    step, _, in_band = behaviour.choose_medium([[20, 500.0], [30, 1300.0]], history, 1000.0, 1.0)
    assert (step, in_band) == (30, False)  # none in the band: the nearest to the level
    # the history counted from the replay's warm-up on: the episode ending at 5 left out
    checked = [[20, 950.0], [40, 1080.0]]
    assert behaviour.choose_medium(checked, history, 1000.0, 100.0, since=5)[0] == 20
    assert [c[2] for c in checked] == [100.0, 700.0]


def test_the_replay_plan_covers_the_history_in_at_most_eight_stretches():
    plan = behaviour.replay_plan(medium_step=310_000, learning_starts=10_000, grid=10_000)
    assert plan[0]["from"] == 10_000 and plan[-1]["to"] == 310_000
    assert all(a["to"] == b["from"] for a, b in zip(plan, plan[1:], strict=False))
    assert len(plan) <= behaviour.MAX_REPLAY_SEGMENTS
    assert all(s["from"] <= s["snapshot"] <= s["to"] and s["snapshot"] % 10_000 == 0 for s in plan)
    assert behaviour.replay_plan(10_000, 10_000, 10_000) == []


def _fake_run(work: Path, returns: dict[int, float], seed: int = 0) -> None:
    """A training run's work folder as `generators.sac.train` leaves it: random actors of SB3's
    shapes as snapshots, and a log that claims `returns` for them."""
    rng = np.random.default_rng(seed)
    (work / "snapshots").mkdir(parents=True)
    rows = []
    for step, ret in returns.items():
        arrays = {"l0_w": rng.normal(0, 0.3, (256, 11)), "l0_b": np.zeros(256),
                  "l1_w": rng.normal(0, 0.06, (256, 256)), "l1_b": np.zeros(256),
                  "mu_w": rng.normal(0, 0.06, (3, 256)), "mu_b": np.zeros(3),
                  "log_std_w": np.zeros((3, 256)), "log_std_b": np.full(3, -1.0)}
        np.savez(work / "snapshots" / f"step_{step:07d}.npz",
                 **{k: v.astype(np.float32) for k, v in arrays.items()})
        rows.append({"kind": "episode", "step": step - 1, "return": ret / 2, "length": 100})
        rows.append({"kind": "snapshot", "step": step, "eval_return": ret, "eval_std": 1.0,
                     "episodes": 5, "wall_s": step / 50, "cpu_s": step / 50})
    (work / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (work / "meta.json").write_text(json.dumps({
        "env": "hopper", "learner": "stable-baselines3 SAC", "sb3_version": "test",
        "plan": {"seed": seed, "snapshot_every": 10_000},
        "settings": {"learning_starts": 10_000}}))


@pytest.fixture()
def stored_hopper(tmp_path, monkeypatch):
    """Hopper policies exported from a made-up run into a policy folder of the test's own."""
    work = tmp_path / "run"
    _fake_run(work, {s: 100.0 * s / 10_000 for s in range(10_000, 70_001, 10_000)})
    monkeypatch.setattr(behaviour, "POLICY_DIR", tmp_path / "policies")
    meta = behaviour.export_policies("hopper", work, eval_episodes=2, workers=1, progress=False)
    return work, meta


def test_export_takes_the_snapshots_near_the_medium_level_and_re_evaluates_them(stored_hopper):
    work, meta = stored_hopper
    path = behaviour.policy_path("hopper")
    assert path.exists() and path.stat().st_size < 2_000_000
    # the candidates are the (up to 8) snapshots before the expert's (medium is early-stopped)
    # whose logged return is nearest D4RL's 1422; random actors are nowhere near it, so the
    # nearest re-evaluated one is taken
    steps = list(range(10_000, 70_001, 10_000))
    early = [s for s in steps if s < meta["expert"]["step"]] or steps
    assert [c[0] for c in meta["medium"]["candidates"]] == early
    assert meta["medium"]["in_band"] is False
    chosen = min(meta["medium"]["candidates"], key=lambda c: abs(c[1] - 1422.1))
    assert meta["medium"]["step"] == chosen[0] and meta["medium"]["target"] == 1422.1
    best = max(meta["expert"]["candidates"], key=lambda c: c[1])
    assert meta["expert"]["step"] == best[0]
    # the recorded return is what the stored (float16) actor gets
    z = np.load(path)
    actor = behaviour.SACActor.from_arrays({k: z[k] for k in z.files if k != "meta"}, "medium_",
                                           LOW, HIGH)
    with RolloutPool("Hopper-v5", workers=1) as pool:
        again = pool.evaluate(actor, 2, 20_000 + meta["medium"]["step"]).mean()
    assert again == pytest.approx(meta["medium"]["return"], abs=0.1)
    segs = meta["replay_segments"]
    assert not segs or segs[-1]["to"] == meta["medium"]["step"]
    # the history the medium-replay rebuilds: from D4RL's 1,000-step warm-up on
    assert meta["learner_history_until_medium"]["transitions"] == meta["medium"]["step"] - 9_000


def test_generated_from_the_stored_file_is_deterministic_and_says_where_it_came_from(
        stored_hopper, tmp_path, monkeypatch):
    monkeypatch.setenv("CONDT_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    spec = get_spec("hopper-medium-expert")
    a = behaviour.to_generated(spec, 3000, seed=3, progress=False, workers=1)
    b = behaviour.to_generated(spec, 3000, seed=3, progress=False, workers=2)
    c = behaviour.to_generated(spec, 3000, seed=4, progress=False, workers=1)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions[:100], c.actions[:100])
    assert a.num_transitions == 3000 and a.source == "generated:sac-seed3"
    assert a.metadata["generator"] == "sac-d4rl-recipe"
    assert a.metadata["d4rl_mean_return"] == pytest.approx(2089.3)
    assert np.all(np.abs(a.actions) <= 1.0)
    store.invalidate_cache()


def test_medium_replay_starts_with_d4rls_uniform_warm_up_and_keeps_its_proportions(
        stored_hopper, tmp_path, monkeypatch):
    _, meta = stored_hopper
    pol = behaviour.load_policies("hopper", LOW, HIGH)
    # D4RL's learner's 1,000 random steps, the last of our learner's 10,000
    assert isinstance(pol.replay[0][2], behaviour.UniformActions)
    assert pol.replay[0][:2] == (9_000, 10_000) and pol.replay[-1][1] == meta["medium"]["step"]
    ours = behaviour.load_policies("hopper", LOW, HIGH, replay_warmup="learner")
    assert ours.replay[0][:2] == (0, 10_000)
    assert [r[:2] for r in ours.replay[1:]] == [r[:2] for r in pol.replay[1:]]
    with pytest.raises(ValueError, match="d4rl, learner"):
        behaviour.load_policies("hopper", LOW, HIGH, replay_warmup="rlkit")
    with RolloutPool("Hopper-v5", workers=1) as pool:
        eps = behaviour.replay_episodes(pool, pol, seed=0, progress=False, limit=2000)
        long_eps = behaviour.replay_episodes(pool, ours, seed=0, progress=False, limit=2000)
    # each stretch shrinks in proportion: the warm-up's share of 2,000 follows its length
    for p, e in ((pol, eps), (ours, long_eps)):
        assert abs(sum(len(x) for x in e) - 2000) <= len(p.replay)
    total = sum(b - a for a, b, _ in pol.replay)
    warm = round(1_000 * 2000 / total)
    assert abs(sum(len(x) for x in eps[:_episodes_covering(eps, warm)]) - warm) < 200
    assert np.abs(eps[0].actions).max() <= 1.0


def _episodes_covering(eps: list, n: int) -> int:
    """How many leading episodes hold the first `n` transitions."""
    seen = 0
    for i, e in enumerate(eps):
        seen += len(e)
        if seen >= n:
            return i + 1
    return len(eps)


def test_the_warm_up_choice_is_medium_replays_own_setting_and_its_provenance(
        stored_hopper, tmp_path, monkeypatch):
    from condt.data.generators import generate

    monkeypatch.setenv("CONDT_HOME", str(tmp_path / "home3"))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    d4rl = generate("hopper-medium-replay", transitions=1200, progress=False, workers=1)
    ours = generate("hopper-medium-replay", transitions=1200, progress=False, workers=1,
                    replay_warmup="learner")
    assert d4rl.metadata["replay_warmup"] == {"choice": "d4rl", "steps": 1_000,
                                              "learner_steps": 10_000}
    assert ours.metadata["replay_warmup"]["steps"] == 10_000
    assert d4rl.metadata["generation_key"] != ours.metadata["generation_key"]
    with pytest.raises(ValueError, match="medium-replay only"):
        generate("hopper-medium", transitions=500, replay_warmup="learner")
    store.invalidate_cache()


def test_generate_chooses_sac_where_policies_are_stored_and_refuses_ars_knobs_with_it(
        stored_hopper, tmp_path, monkeypatch):
    from condt.data.generators import generate

    monkeypatch.setenv("CONDT_HOME", str(tmp_path / "home2"))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    ds = generate("hopper-medium", transitions=1500, seed=0, progress=False, workers=1)
    assert ds.source == "generated:sac-seed0" and ds.metadata["policies_sha256"]
    again = generate("hopper-medium", transitions=1500, seed=0, progress=False, workers=1)
    np.testing.assert_array_equal(again.observations, ds.observations)
    with pytest.raises(ValueError, match="ARS settings"):
        generate("hopper-medium", transitions=1500, learner="sac", ars_steps=1000)
    with pytest.raises(ValueError, match="unknown learner"):
        generate("hopper-medium", transitions=1500, learner="td3")
    monkeypatch.setattr(behaviour, "POLICY_DIR", tmp_path / "nothing-here")
    with pytest.raises(ValueError, match="train-policies hopper"):
        generate("hopper-medium", transitions=1500, learner="sac")
    store.invalidate_cache()


def test_the_level_beside_d4rls_is_normalised_with_d4rls_reference_scores():
    from condt.data.catalog import d4rl_level, normalised

    spec = get_spec("halfcheetah-medium")
    assert normalised(spec, -280.178953) == pytest.approx(0.0)
    assert normalised(spec, 12135.0) == pytest.approx(100.0)
    lv = d4rl_level(spec, 4000.0)
    assert lv["d4rl_normalised"] == pytest.approx(40.7, abs=0.05)
    assert lv["normalised"] == pytest.approx(34.5, abs=0.05) and lv["within"] is True
    assert d4rl_level(spec, 3000.0)["within"] is False  # 26.4 against 40.7: 35 % below
    assert d4rl_level(get_spec("breakout"), 10.0) is None
    assert "normalised" not in d4rl_level(spec, None)


def test_data_info_prints_the_level_beside_d4rls(stored_hopper, tmp_path, monkeypatch, capsys):
    from data_helpers import run_cli

    from condt.data.generators import generate

    monkeypatch.setenv("CONDT_HOME", str(tmp_path / "home3"))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    generate("hopper-medium", transitions=1200, seed=0, progress=False, workers=1)
    assert run_cli("data", "info", "hopper-medium") == 0
    out = capsys.readouterr().out
    assert "D4RL's hopper-medium-v2: 44.3 (1,000,000 transitions)" in out
    assert "behaviour.learner: stable-baselines3 SAC" in out
    assert "behaviour.medium: step" in out
    store.invalidate_cache()


@pytest.mark.slow(reason="trains Stable-Baselines3's SAC for a few hundred steps, twice")
def test_training_stops_on_sigterm_with_its_state_and_goes_on_from_there(tmp_path):
    pytest.importorskip("stable_baselines3")
    import os
    import signal
    import threading
    import time

    from condt.data.generators.sac import SACSettings, TrainPlan, train

    work = tmp_path / "run"
    settings = SACSettings(learning_starts=100, buffer_size=5000)
    plan = TrainPlan(env="hopper", steps=100_000, snapshot_every=200, resume_every=100_000,
                     eval_episodes=1)
    def stop_once_training() -> None:  # SIGTERM once the first snapshot shows it is learning
        for _ in range(3000):
            if (work / "snapshots" / "step_0000200.npz").exists():
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.1)

    watcher = threading.Thread(target=stop_once_training, daemon=True)
    watcher.start()
    train(plan, settings, workdir=work, progress=False)
    watcher.join(timeout=5)
    stopped = json.loads((work / "resume" / "state.json").read_text())["step"]
    assert 0 < stopped < 100_000
    plan = TrainPlan(env="hopper", steps=stopped + 250, snapshot_every=200,
                     resume_every=100_000, eval_episodes=1)
    train(plan, settings, workdir=work, progress=False)
    assert json.loads((work / "resume" / "state.json").read_text())["step"] == stopped + 250
    snaps, _ = behaviour._read_log(work)
    steps = [r["step"] for r in snaps]
    assert steps == sorted(set(steps)) and steps[-1] > stopped
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(
        signal.getsignal(signal.SIGTERM))


@pytest.mark.parametrize("env", [e for e in ("hopper", "halfcheetah", "walker2d")
                                 if behaviour.has_policies(e)])
def test_the_committed_policies_act_at_their_recorded_levels(env, tmp_path, monkeypatch):
    """The policy files in the repository give what their provenance says: the medium policy's
    episodes average its recorded return (within 10 % of it, or 3 standard errors where
    episodes that fall vary more), within 10 % of D4RL's medium level."""
    from condt.data.catalog import D4RL_MEAN_RETURN

    monkeypatch.setenv("CONDT_HOME", str(tmp_path))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    store.invalidate_cache()
    spec = get_spec(f"{env}-medium")
    ds = behaviour.to_generated(spec, 3000 if env == "halfcheetah" else 10_000, seed=0, progress=False)
    # the episodes that ended (fell or reached the horizon); the last one is cut by the budget
    ended = ds.terminals[ds.episode_starts + ds.episode_lengths - 1] | (ds.episode_lengths == spec.max_ep_len)
    rets = ds.episode_returns[ended]
    recorded = ds.metadata["policy_returns"]["medium"]
    se = rets.std(ddof=1) / np.sqrt(len(rets)) if len(rets) > 1 else 0.0
    assert len(rets) and abs(rets.mean() - recorded) <= max(0.1 * recorded, 3 * se), (rets, recorded)
    assert abs(recorded - D4RL_MEAN_RETURN[spec.name]) <= 0.1 * D4RL_MEAN_RETURN[spec.name]
    store.invalidate_cache()
