"""The rate book: this machine's measured step rates by kind of run, and its calibration, in one
JSON file (``$CONDT_HOME/step_rates.json`` unless `CONDT_STEP_RATES_FILE` names another), one
section per machine (`condt.throughput.machine_id`: rates are only valid where they were
measured). Written whole and replaced, so a reader never sees half a file."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from condt.throughput import Rates, machine_id
from service.core.config import get_settings

CALIBRATION = "_calibration"  # the machine's section's entry of finished runs' ratios


def rates_file() -> Path:
    """Where the service keeps its rate book (`Settings.step_rates_file`)."""
    return get_settings().resolved_step_rates_file()


def from_entry(entry: dict[str, Any] | None) -> Rates | None:
    """A stored entry's rates; None where there is none or an older version wrote it (its kind is
    measured again)."""
    try:
        return None if entry is None else Rates.from_json(entry)
    except (KeyError, TypeError):
        return None


class RateBook:
    """The measured rates of this machine, on disk (`path`)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()

    def _read(self) -> dict[str, Any]:
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, ValueError):
            return {}

    def entries(self) -> dict[str, dict[str, Any]]:
        """This machine's stored entries by key: the rates' fields, and, for kinds measured by
        this version, "group", "flops" and "seconds" (the measurement's wall time)."""
        return {k: v for k, v in self._read().get(machine_id(), {}).items() if not k.startswith("_")}

    def get(self, key: str) -> Rates | None:
        return from_entry(self.entries().get(key))

    def _update(self, change: Callable[[dict[str, Any]], None]) -> None:
        with self._lock:
            data = self._read()
            change(data.setdefault(machine_id(), {}))
            tmp = self.path.with_suffix(".tmp")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
            tmp.replace(self.path)

    def store(self, key: str, entry: dict[str, Any]) -> None:
        """Keep `entry` (a kind's rates, with its group, FLOPs and seconds) under `key`."""
        self._update(lambda machine: machine.__setitem__(key, entry))

    def calibration_ratios(self) -> dict[str, float]:
        """Finished runs' wall seconds over their predicted seconds, by run ("<instance>/<id>")."""
        return dict(self._read().get(machine_id(), {}).get(CALIBRATION, {}))

    def set_calibration(self, instance: str, ratios: dict[str, float]) -> None:
        """Keep `ratios` as the service `instance`'s runs (its recent ones: the older are dropped);
        other services' runs on this machine stay."""
        def change(machine: dict[str, Any]) -> None:
            others = {k: v for k, v in machine.get(CALIBRATION, {}).items()
                      if not k.startswith(instance + "/")}
            machine[CALIBRATION] = others | ratios
        self._update(change)
