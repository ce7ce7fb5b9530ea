"""JSON-safe values: the one NaN cleaner of the service (MLflow and the trainer produce NaNs and
infinities; JSON has neither)."""

from __future__ import annotations

import math
from typing import Any


def clean(value: Any) -> Any:
    """NaN and infinities become None, recursively through dicts, lists and tuples."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    return value
