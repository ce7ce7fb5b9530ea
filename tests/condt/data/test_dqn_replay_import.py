"""DQN-replay (dopamine layout): a tiny directory of .gz checkpoints imports exactly, DT-style."""

from __future__ import annotations

import gzip
from pathlib import Path

import minari
import numpy as np
import pytest
from data_helpers import run_cli, staging_empty, stored_ids

from condt.data.registry import load_dataset


def frame(ckpt: int, i: int) -> np.ndarray:
    f = np.full((84, 84), (7 * i + 31 * ckpt) % 251, dtype=np.uint8)
    f[0, 0], f[0, 1], f[0, 2] = ckpt, i // 256, i % 256  # identifies (checkpoint, index)
    return f


def save_gz(path: Path, arr: np.ndarray) -> None:
    with gzip.open(path, "wb") as f:  # what dopamine's OutOfGraphReplayBuffer.save writes
        np.save(f, arr, allow_pickle=False)


def write_checkpoint(logs: Path, ckpt: int, terminal_at: list[int], size: int) -> None:
    rng = np.random.default_rng(ckpt)
    term = np.zeros(size, dtype=np.uint8)
    term[terminal_at] = 1
    save_gz(logs / f"$store$_observation_ckpt.{ckpt}.gz", np.stack([frame(ckpt, i) for i in range(size)]))
    save_gz(logs / f"$store$_action_ckpt.{ckpt}.gz", rng.integers(0, 4, size).astype(np.int32))
    save_gz(logs / f"$store$_reward_ckpt.{ckpt}.gz", rng.choice([0.0, 1.0], size).astype(np.float32))
    save_gz(logs / f"$store$_terminal_ckpt.{ckpt}.gz", term)
    save_gz(logs / f"add_count_ckpt.{ckpt}.gz", np.array(size * (ckpt + 1)))
    save_gz(logs / f"invalid_range_ckpt.{ckpt}.gz", np.arange(4))


def load_gz(path: Path) -> np.ndarray:
    with gzip.open(path, "rb") as f:
        return np.load(f, allow_pickle=False)


@pytest.fixture
def replay_dir(tmp_path: Path) -> Path:
    logs = tmp_path / "Breakout" / "1" / "replay_logs"
    logs.mkdir(parents=True)
    write_checkpoint(logs, 0, terminal_at=[4, 12, 20, 33, 40], size=45)
    write_checkpoint(logs, 1, terminal_at=[2, 9, 19, 25], size=30)
    return tmp_path


def expected_trajectories(logs: Path) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    """By hand: complete trajectories after each checkpoint's first terminal, the tail dropped."""
    out = {}
    for ckpt, ends in ((0, [4, 12, 20, 33, 40]), (1, [2, 9, 19, 25])):
        arrays = {k: load_gz(logs / f"$store$_{k}_ckpt.{ckpt}.gz")
                  for k in ("observation", "action", "reward")}
        for a, b in zip(ends[:-1], ends[1:], strict=True):
            out[(ckpt, a + 1)] = {k: v[a + 1:b + 1] for k, v in arrays.items()}
    return out


def test_dqn_replay_import_then_load_gives_whole_trajectories_frames_and_rtg(home: Path,
                                                                              replay_dir: Path):
    assert run_cli("data", "import", "dqn-replay", str(replay_dir), "--game", "breakout",
                   "--transitions", "1000", "--trajectories-per-buffer", "2", "--quiet") == 0
    ds = load_dataset("breakout")
    expected = expected_trajectories(replay_dir / "Breakout" / "1" / "replay_logs")
    assert ds.source == "dqn-replay:Breakout/1" and ds.frame_stack == 4
    assert ds.num_episodes == len(expected) == 7
    assert ds.observations.dtype == np.uint8 and ds.observations.shape[1:] == (84, 84)
    seen = set()
    for s, n in zip(ds.episode_starts, ds.episode_lengths, strict=True):
        key = (int(ds.observations[s, 0, 0]),
               int(ds.observations[s, 0, 1]) * 256 + int(ds.observations[s, 0, 2]))
        seen.add(key)
        want = expected[key]
        np.testing.assert_array_equal(ds.observations[s:s + n], want["observation"])
        np.testing.assert_array_equal(ds.actions[s:s + n], want["action"])
        np.testing.assert_array_equal(ds.rewards[s:s + n], want["reward"])
        r = want["reward"].astype(np.float64)
        np.testing.assert_allclose(ds.returns_to_go[s:s + n], r[::-1].cumsum()[::-1])
        np.testing.assert_array_equal(ds.timesteps[s:s + n], np.arange(n))
        assert ds.terminals[s + n - 1] and not ds.terminals[s:s + n - 1].any()
    assert seen == set(expected)
    # stacks of 4 are built at sample time, repeating an episode's first frame
    s = int(ds.episode_starts[1])
    stack = ds.states(np.array([s, s + 2]))
    assert stack.shape == (2, 4, 84, 84)
    pixels = np.rint(stack * 255).astype(np.uint8)
    np.testing.assert_array_equal(pixels[0], np.repeat(ds.observations[s][None], 4, 0))
    np.testing.assert_array_equal(pixels[1, 2:], ds.observations[s + 1:s + 3])
    assert minari.load_dataset("condt/imported/breakout/dqn-replay-1pct-v0").total_steps == ds.num_transitions


def test_dqn_replay_stops_at_a_trajectory_boundary_once_enough_steps(home: Path, replay_dir: Path):
    assert run_cli("data", "import", "dqn-replay", str(replay_dir / "Breakout" / "1" / "replay_logs"),
                   "--game", "breakout", "--transitions", "10", "--quiet") == 0
    ds = load_dataset("breakout")
    assert 10 <= ds.num_transitions <= 10 + 13 and ds.num_episodes <= 2


@pytest.mark.parametrize("problem, expect", [
    ("truncated", "truncated"),
    ("pickle", "refusing to unpickle"),
    ("shape", "expected uint8"),
    ("game", "unknown Atari game 'tetris'"),
    ("empty", "no DQN-replay files"),
    ("actions", "is this the right game?"),
])
def test_bad_dqn_replay_input_gives_clear_errors_and_leaves_nothing(home: Path, replay_dir: Path,
                                                                    capsys, problem: str, expect: str):
    logs = replay_dir / "Breakout" / "1" / "replay_logs"
    game, target = "breakout", replay_dir
    if problem == "truncated":
        p = logs / "$store$_observation_ckpt.0.gz"
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    elif problem == "pickle":
        with gzip.open(logs / "$store$_terminal_ckpt.1.gz", "wb") as f:
            np.save(f, np.array([object()] * 3, dtype=object), allow_pickle=True)
    elif problem == "shape":
        save_gz(logs / "$store$_observation_ckpt.1.gz", np.zeros((30, 42, 42), dtype=np.uint8))
    elif problem == "game":
        game = "tetris"
    elif problem == "empty":
        target = replay_dir / "nothing-here"
        target.mkdir()
    else:
        save_gz(logs / "$store$_action_ckpt.1.gz", np.full(30, 9, dtype=np.int32))
    code = run_cli("data", "import", "dqn-replay", str(target), "--game", game, "--quiet",
                   "--transitions", "1000")
    assert code == 2
    err = capsys.readouterr().err
    assert expect in err
    if problem in ("truncated", "pickle", "shape"):
        assert str(logs) in err  # names the file
    assert stored_ids(home) == [] and staging_empty(home)
