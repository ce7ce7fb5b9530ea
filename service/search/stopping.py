"""Early stopping: Tune's ASHA (`AsyncHyperBandScheduler`) judges a search's runs at its rungs.

ASHA decides: a run stops when `on_trial_result` answers STOP. To say *why*, the stopper keeps
its own record of the values seen at each rung (ASHA's rungs are at grace period x
reduction_factor^k main steps, and a run's first result at or past a rung it has not reached
before is the value recorded there), so the reason never reads ASHA's private bookkeeping.
"""

from __future__ import annotations

import math
import pickle
from types import SimpleNamespace
from typing import Any

import numpy as np

from condt import mlflow_names as names
from service.search.tune import import_tune, restored, saved

Rungs = dict[float, dict[str, float]]  # milestone (main steps) -> run id -> value (larger: better)


def rung_milestones(grace: int, max_t: int, reduction_factor: float) -> list[float]:
    """ASHA's rungs (one bracket), highest first: grace x reduction_factor^k up to max_t."""
    count = int(np.log(max_t / grace) / np.log(reduction_factor) + 1)
    return [grace * reduction_factor ** k for k in reversed(range(count))]


def record_at_rung(rungs: Rungs, milestones: list[float], trial_id: str, main_step: int,
                   value: float, reduction_factor: float) -> tuple[float, float, int] | None:
    """Record the result at its rung, as ASHA does; the rung's milestone, the cutoff the runs
    recorded there before set (NaN: none yet) and how many they were. None: no rung to record at."""
    for milestone in milestones:
        recorded = rungs.setdefault(milestone, {})
        if main_step < milestone or trial_id in recorded:
            continue
        cutoff = (float(np.nanpercentile(list(recorded.values()), (1 - 1 / reduction_factor) * 100))
                  if recorded else math.nan)
        earlier = len(recorded)
        recorded[trial_id] = value
        return milestone, cutoff, earlier
    return None


class EarlyStopper:
    """ASHA, one per variant x dataset; a run is a Tune trial (id: its run id) whose time is its
    main step."""

    def __init__(self, search: dict[str, Any], state: bytes | None) -> None:
        self.search = search
        state_of = pickle.loads(state) if state else {}
        self._saved: dict[str, bytes] = dict(state_of.get("groups", {}))
        self._live: dict[str, Any] = {}
        self.rungs: dict[str, Rungs] = state_of.get("rungs", {})
        self.added: set[str] = set(state_of.get("added", ()))
        self.changed = False

    @property
    def reduction_factor(self) -> float:
        return float((self.search.get("asha") or {}).get("reduction_factor", 2.0))

    def _scheduler(self, group: str, max_t: int, grace_period: int):
        import_tune()
        from ray.tune.schedulers import ASHAScheduler

        if group not in self._live:
            sched = ASHAScheduler(time_attr="main_step", metric=self.search.get("metric"),
                                  mode=self.search.get("mode", "max"), max_t=max_t,
                                  grace_period=min(grace_period, max_t),
                                  reduction_factor=self.reduction_factor)
            if group in self._saved:
                restored(sched, self._saved[group])
            self._live[group] = sched
        return self._live[group]

    def consider(self, trial_id: str, group: str, main_step: int, value: float, *, max_t: int,
                 grace_period: int) -> str | None:
        """Tell ASHA the run's latest result; the reason to stop it, if ASHA says STOP."""
        import_tune()
        from ray.tune.schedulers import TrialScheduler

        if main_step <= 0 or main_step >= max_t or not math.isfinite(value):
            return None  # nothing to judge yet; at the end the run stops by itself
        sched = self._scheduler(group, max_t, grace_period)
        trial = SimpleNamespace(trial_id=trial_id)
        if trial_id not in self.added:
            sched.on_trial_add(None, trial)
            self.added.add(trial_id)
            self.changed = True
        sign = -1.0 if self.search.get("mode", "max") == "min" else 1.0
        milestones = rung_milestones(min(grace_period, max_t), max_t, self.reduction_factor)
        rung = record_at_rung(self.rungs.setdefault(group, {}), milestones, trial_id, main_step,
                              sign * value, self.reduction_factor)
        action = sched.on_trial_result(None, trial, {"main_step": main_step, self.search["metric"]: value})
        if rung is not None:
            self.changed = True  # the value was recorded at a rung
        if action != TrialScheduler.STOP:
            return None
        return self._reason(main_step, value, rung, sign)

    def _reason(self, main_step: int, value: float, rung: tuple[float, float, int] | None,
                sign: float) -> str:
        where = ""
        if rung is not None and rung[2] > 0:  # none: a state saved before the record was kept
            milestone, cutoff, n = rung
            side = "above" if sign < 0 else "below"
            where = (f", {side} the cutoff {sign * cutoff:.4g} that {n} earlier "
                     f"run{'s' if n != 1 else ''} set at the rung of {milestone:g} main steps")
        return f"stopped early by ASHA at main step {main_step}: {self.search['metric']} = {value:.4g}{where}"

    def dump(self) -> bytes:
        groups = dict(self._saved)
        for group, sched in self._live.items():
            groups[group] = saved(sched)
        return pickle.dumps({"groups": groups, "rungs": self.rungs, "added": sorted(self.added)})


def grace_period(search: dict[str, Any], eval_steps: list[int], log_every: int) -> int:
    """Main steps before ASHA may stop a run: as given, else the run's first evaluation (an
    eval/ metric) or its first logged step (a loss or similarity)."""
    given = (search.get("asha") or {}).get("grace_period")
    if given:
        return int(given)
    if search["metric"].startswith(names.EVAL_PREFIX) and eval_steps:
        return eval_steps[0]
    return max(1, log_every)
