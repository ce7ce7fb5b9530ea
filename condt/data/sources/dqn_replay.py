"""DQN-replay (google-research/batch_rl, dopamine layout) → `OfflineDataset`, streaming.

A run's ``replay_logs`` folder holds, per checkpoint N, gzip-compressed ``np.save`` files
``$store$_{observation,action,reward,terminal}_ckpt.N.gz`` (single 84x84 uint8 frames, int32
actions, float32 rewards, uint8 terminal flags: dopamine's ``circular_replay_buffer.py`` format).

We follow DT's convention (``atari/create_dataset.py``): pick a random checkpoint, read whole
trajectories from where the last visit to it stopped, at most ``trajectories_per_buffer`` per visit
and only within the first 100k indices, until about 1 % of the data (500k transitions) is
collected. Differences, on purpose (docs/fidelity.md items 22 and 24):

* exactly ``trajectories_per_buffer`` trajectories per visit (the reference takes one more);
* a trajectory cut by the 100k limit is dropped together with its bookkeeping, and a checkpoint
  with no complete trajectory left is never picked again (the reference keeps its stale
  ``done_idxs`` and can loop forever on an exhausted checkpoint);
* the fragment before a checkpoint's first terminal (an episode begun in the previous checkpoint)
  is skipped, so every trajectory starts at its true first step;
* collection stops at the first trajectory boundary at or past the requested size;
* no cache file that ignores seed and size: the result goes to the Minari store, keyed by name.

Memory: the plan is made from the terminal flags alone, then each checkpoint's frames are
decompressed once, in chunks, straight into one preallocated ``(N, 84, 84)`` uint8 array — about
7.1 kB per transition (3.5 GB for 500k), never the 7 GB checkpoint. Files are parsed with numpy's
``.npy`` header reader; nothing is ever unpickled.
"""

from __future__ import annotations

import gzip
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from tqdm.auto import tqdm

from condt.data.catalog import DATASETS
from condt.data.sources import DataInputError
from condt.data.trajectories import OfflineDataset

STORE_KEYS = ("observation", "action", "reward", "terminal")
FRAME_SHAPE = (84, 84)
MAX_INDEX = 100_000  # DT reads only the first 100k indices of each 1M checkpoint
NUM_ACTIONS = {"breakout": 4, "pong": 6, "qbert": 6, "seaquest": 18}  # ALE minimal action sets
GAME_DIRS = {"breakout": "Breakout", "pong": "Pong", "qbert": "Qbert", "seaquest": "Seaquest"}
_FILE_RE = re.compile(r"^\$store\$_(observation|action|reward|terminal)_ckpt\.(\d+)\.gz$")
_READ_ERRORS = (OSError, EOFError, zlib.error, ValueError)


def check_game(game: str) -> str:
    game = game.lower()
    if game not in NUM_ACTIONS:
        raise DataInputError(f"unknown Atari game '{game}'; the paper's games are "
                             f"{', '.join(NUM_ACTIONS)}")
    return game


# -- .npy inside gzip, read safely and as a stream -----------------------------------------------
class NpyStream:
    """Sequential reader of an ``np.save`` array inside a ``.gz`` file (header parsed, no pickle)."""

    def __init__(self, path: Path):
        self.path = path
        self._f: IO[bytes] = gzip.open(path, "rb")
        try:
            major, minor = np.lib.format.read_magic(self._f)
            if (major, minor) == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(self._f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(self._f)
        except _READ_ERRORS as e:
            self.close()
            raise DataInputError(f"{path}: not a gzip-compressed .npy array ({e}); the file is "
                                 "truncated or corrupt") from e
        if dtype.hasobject:
            self.close()
            raise DataInputError(f"{path}: holds Python objects; refusing to unpickle it")
        if fortran and len(shape) > 1:
            self.close()
            raise DataInputError(f"{path}: Fortran-ordered arrays are not supported")
        self.shape: tuple[int, ...] = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.row_shape = self.shape[1:]
        self.row_bytes = int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize
        self.rows_read = 0

    def read(self, rows: int) -> np.ndarray:
        """The next `rows` rows (fewer at the end of the array)."""
        rows = max(0, min(rows, (self.shape[0] if self.shape else 1) - self.rows_read))
        try:
            raw = self._f.read(rows * self.row_bytes)
        except _READ_ERRORS as e:
            raise DataInputError(f"{self.path}: decompression failed after row {self.rows_read} "
                                 f"({e}); the file is truncated or corrupt") from e
        if len(raw) != rows * self.row_bytes:
            raise DataInputError(f"{self.path}: ends after "
                                 f"{self.rows_read + len(raw) // max(self.row_bytes, 1)} "
                                 f"of {self.shape[0]} rows; the file is truncated")
        self.rows_read += rows
        return np.frombuffer(raw, dtype=self.dtype).reshape((rows, *self.row_shape))

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> NpyStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_prefix(path: Path, rows: int) -> np.ndarray:
    with NpyStream(path) as s:
        if len(s.shape) == 0:
            raise DataInputError(f"{path}: holds a scalar, expected an array")
        return s.read(rows).copy()


# -- locating checkpoints ----------------------------------------------------------------------
def find_replay_logs(directory: Path, game: str, run: int = 1) -> Path:
    """The folder holding the ``$store$_*`` files: `directory` itself, ``<run>/replay_logs`` or
    ``<Game>/<run>/replay_logs`` below it."""
    candidates = [directory, directory / str(run) / "replay_logs",
                  directory / GAME_DIRS[game] / str(run) / "replay_logs", directory / "replay_logs"]
    for d in candidates:
        if d.is_dir() and any(_FILE_RE.match(p.name) for p in d.iterdir()):
            return d
    raise DataInputError(f"{directory}: no DQN-replay files ($store$_observation_ckpt.N.gz ...) "
                         f"here or in {run}/replay_logs or {GAME_DIRS[game]}/{run}/replay_logs")


def list_checkpoints(logs: Path) -> dict[int, dict[str, Path]]:
    """Complete checkpoints: suffix → {observation, action, reward, terminal: path}."""
    found: dict[int, dict[str, Path]] = {}
    for p in logs.iterdir():
        m = _FILE_RE.match(p.name)
        if m:
            found.setdefault(int(m.group(2)), {})[m.group(1)] = p
    complete = {k: v for k, v in sorted(found.items()) if len(v) == len(STORE_KEYS)}
    if not complete:
        raise DataInputError(f"{logs}: no checkpoint has all four $store$_{{{','.join(STORE_KEYS)}}}"
                             "_ckpt.N.gz files")
    return complete


# -- the DT sampling plan ----------------------------------------------------------------------
@dataclass
class _Buffer:
    suffix: int
    ends: np.ndarray  # indices (< MAX_INDEX) of terminal steps
    cursor: int  # first index of the next trajectory to read
    ranges: list[tuple[int, int, int]] = field(default_factory=list)  # (start, end_excl, out_pos)

    def next_trajectories(self, k: int) -> list[tuple[int, int]]:
        later = self.ends[self.ends >= self.cursor][:k]
        out, s = [], self.cursor
        for e in later.tolist():
            out.append((s, e + 1))
            s = e + 1
        return out


def plan(terminals: dict[int, np.ndarray], transitions: int, trajectories_per_buffer: int,
         rng: np.random.Generator) -> tuple[list[_Buffer], int, list[tuple[int, int, int]]]:
    """Which index ranges to take from which checkpoint, in DT's visiting order.

    Returns the buffers (with their ranges), the total size, and the trajectories in output order
    as (suffix, start, end_excl).
    """
    buffers = {}
    for suffix, term in terminals.items():
        ends = np.flatnonzero(term[:MAX_INDEX])
        if len(ends) >= 2:  # the first end closes the fragment begun in the previous checkpoint
            buffers[suffix] = _Buffer(suffix, ends, cursor=int(ends[0]) + 1)
    active = sorted(buffers)
    total, order = 0, []
    while total < transitions and active:
        suffix = active[int(rng.integers(len(active)))]
        buf = buffers[suffix]
        trajs = buf.next_trajectories(trajectories_per_buffer)
        if len(trajs) < trajectories_per_buffer:
            active.remove(suffix)  # what is left before index 100k is a cut trajectory
        for s, e in trajs:
            buf.ranges.append((s, e, total))
            order.append((suffix, s, e))
            total += e - s
            buf.cursor = e
            if total >= transitions:
                break
    return [b for b in buffers.values() if b.ranges], total, order


def read_dqn_replay(directory: str | Path, game: str, transitions: int = 500_000, seed: int = 0,
                    trajectories_per_buffer: int = 10, num_buffers: int = 50, run: int = 1,
                    progress: bool = True) -> OfflineDataset:
    """Import about `transitions` steps of DQN-replay `game` following DT's 1 % convention."""
    game = check_game(game)
    directory = Path(directory)
    if not directory.is_dir():
        raise DataInputError(f"{directory}: no such directory")
    if transitions <= 0 or trajectories_per_buffer <= 0:
        raise DataInputError("--transitions and trajectories per buffer must be positive")
    logs = find_replay_logs(directory, game, run)
    ckpts = list_checkpoints(logs)
    ckpts = dict(list(ckpts.items())[-num_buffers:])  # DT: the last `num_buffers` checkpoints
    terminals = {s: read_prefix(f["terminal"], MAX_INDEX).astype(bool) for s, f in ckpts.items()}
    rng = np.random.default_rng(seed)
    buffers, total, order = plan(terminals, transitions, trajectories_per_buffer, rng)
    if total == 0:
        raise DataInputError(f"{logs}: no complete trajectory in the first {MAX_INDEX} steps of "
                             f"any checkpoint ({len(ckpts)} checked)")

    frames = np.empty((total, *FRAME_SHAPE), dtype=np.uint8)
    actions = np.empty(total, dtype=np.int64)
    rewards = np.empty(total, dtype=np.float32)
    bar = tqdm(total=total, desc=f"dqn-replay {game}", unit="step", disable=not progress)
    for buf in buffers:
        files = ckpts[buf.suffix]
        need = max(e for _, e, _ in buf.ranges)
        small = {k: read_prefix(files[k], need) for k in ("action", "reward")}
        for k, arr in small.items():
            if len(arr) < need:
                raise DataInputError(f"{files[k]}: has {len(arr)} rows, the terminal file has more")
        a, r = small["action"], small["reward"]
        if not np.issubdtype(a.dtype, np.integer):
            raise DataInputError(f"{files['action']}: actions are {a.dtype}, expected integers")
        if not np.isfinite(r.astype(np.float64)).all():
            raise DataInputError(f"{files['reward']}: rewards contain NaN or infinite values")
        for s, e, pos in buf.ranges:
            actions[pos:pos + e - s] = a[s:e]
            rewards[pos:pos + e - s] = r[s:e]
        _stream_frames(files["observation"], buf.ranges, need, frames, bar)
    bar.close()
    n_act = NUM_ACTIONS[game]
    if actions.min() < 0 or actions.max() >= n_act:
        raise DataInputError(f"{logs}: action ids span {actions.min()}..{actions.max()}, but "
                             f"{game} has {n_act} actions; is this the right game?")
    lengths = np.array([e - s for _, s, e in order], dtype=np.int64)
    terminal_flags = np.zeros(total, dtype=bool)
    terminal_flags[np.cumsum(lengths) - 1] = True
    spec = DATASETS[game]
    metadata: dict[str, Any] = {
        "generator": "dqn-replay-import",
        "directory": str(logs.resolve()),
        "checkpoints_used": sorted(b.suffix for b in buffers),
        "checkpoints_found": sorted(ckpts),
        "seed": seed,
        "transitions_requested": transitions,
        "trajectories_per_buffer": trajectories_per_buffer,
        "max_index_per_checkpoint": MAX_INDEX,
        "num_actions": n_act,
        "reward_values": np.unique(rewards)[:32].tolist(),
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "ref_scores_from": "dqn-paper random/human",
        "env_kwargs": dict(spec.env_kwargs),
        "preprocessing": "dopamine: 84x84 grayscale, frameskip 4 (sticky actions p=0.25 at collection)",
        "description": f"DQN-replay {game} run {run}, DT 1% convention, {total} steps",
    }
    return OfflineDataset(
        name=game, env_id=spec.env_id, observations=frames, actions=actions, rewards=rewards,
        episode_starts=np.concatenate([[0], np.cumsum(lengths)[:-1]]), episode_lengths=lengths,
        source=f"dqn-replay:{GAME_DIRS[game]}/{run}", terminals=terminal_flags,
        metadata=metadata, frame_stack=4,
    )


def _stream_frames(path: Path, ranges: list[tuple[int, int, int]], need: int, out: np.ndarray,
                   bar: tqdm, chunk: int = 8192) -> None:
    """Decompress frames [0, need) of one checkpoint in chunks, copying the selected ranges."""
    with NpyStream(path) as s:
        if s.dtype != np.uint8 or s.row_shape != FRAME_SHAPE:
            raise DataInputError(f"{path}: frames are {s.dtype} {s.shape}, expected uint8 "
                                 f"(N, {FRAME_SHAPE[0]}, {FRAME_SHAPE[1]})")
        if s.shape[0] < need:
            raise DataInputError(f"{path}: has {s.shape[0]} frames, the terminal file has more")
        lo = 0
        while lo < need:
            block = s.read(min(chunk, need - lo))
            hi = lo + len(block)
            for rs, re_, pos in ranges:
                a, b = max(rs, lo), min(re_, hi)
                if a < b:
                    out[pos + a - rs:pos + b - rs] = block[a - lo:b - lo]
                    bar.update(b - a)
            lo = hi
