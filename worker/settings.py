"""The worker's settings beyond the core's (`condt.settings`, which the worker reads too): what
only the Ray side reads from the environment."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from condt.settings import reader, setting


@dataclasses.dataclass(frozen=True)
class WorkerSettings:
    ray_tmpdir: Path = setting("RAY_TMPDIR", Path("/tmp"), "where the embedded Ray keeps its "
                               "sockets and logs: a writable directory with free space")


get_worker_settings = reader(WorkerSettings)
