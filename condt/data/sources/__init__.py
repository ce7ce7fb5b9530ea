"""Readers for real offline-RL files: D4RL HDF5 and DQN-replay (dopamine layout).

Minari datasets are read by `condt.data.store.load_minari`. Every reader returns an
`OfflineDataset` and raises `DataInputError` (naming the file and the problem) on bad input.
"""

from __future__ import annotations


class DataInputError(ValueError):
    """A file or directory given to an importer is unusable; the message says which and why."""


# Observation / action sizes of the paper's environments (gymnasium v5 MuJoCo, Adroit v1).
OBS_ACT_DIMS: dict[str, tuple[int, int]] = {
    "hopper": (11, 3),
    "halfcheetah": (17, 6),
    "walker2d": (17, 6),
    "pen": (45, 24),
    "hammer": (46, 26),
    "relocate": (39, 30),
}

__all__ = ["DataInputError", "OBS_ACT_DIMS"]
