"""The workers: the only code that knows Ray.

`worker.trial` runs one trial (one `RunConfig`) in a background thread and reports its state;
`worker.ray_backend` wraps it in a detached, named Ray actor and gives the controller four verbs:
submit, attach, poll and stop. Nothing here imports the service or the database. The records a
trial is described by (`TrialSpec`, `TrialState`, `TrialOutcome`) are `condt.records`'.
"""

from __future__ import annotations

import importlib
from typing import Any

# The controller's view of the workers: the backend and what it raises. `import worker` stays
# free of Ray; `worker.RayBackend` and the rest load `worker.ray_backend` on first use.
PUBLIC = ("RayBackend", "TrialHandle", "WorkerLost", "EmbeddedRayFailed", "EmbeddedRayTimeout")
__all__ = list(PUBLIC)


def __getattr__(name: str) -> Any:
    if name in PUBLIC:
        return getattr(importlib.import_module("worker.ray_backend"), name)
    raise AttributeError(f"module 'worker' has no attribute {name!r}")
