"""Evaluation lanes: a batched CPU evaluation's episodes split over forked processes.

Each lane is a group of episodes rolled out by its own process (forked, so it shares the model's
memory) on its share of torch's threads, one at least: a group's forward runs on one core while
another group steps its envs on the other (`condt.evaluate`'s module docstring; measurements in
docs/performance.md, "Lanes"). How many is the run's ``eval.lanes``: ``"auto"`` takes as many
lanes as torch has threads while each lane gets `min_rows` episodes, a number asks for that many
(at most one per episode), 1 evaluates in the calling process alone. Without fork (any platform
but Linux) there is one.
"""

from __future__ import annotations

import os
import pickle
import sys
import traceback
import warnings
from collections.abc import Callable
from typing import Literal, TypeVar

import torch

T = TypeVar("T")
Lanes = int | Literal["auto"]


def lane_count(lanes: Lanes, episodes: int, min_rows: int = 32) -> int:
    """How many processes a batched CPU evaluation of `episodes` episodes takes (module docstring)."""
    if lanes != "auto" and (isinstance(lanes, bool) or not isinstance(lanes, int) or lanes < 1):
        raise ValueError(f"lanes must be a whole number >= 1 or 'auto', got {lanes!r}")
    if not sys.platform.startswith("linux") or not hasattr(os, "fork"):
        return 1  # fork is what makes a lane cheap: the model's memory is shared, nothing to load
    if lanes == "auto":
        lanes = min(torch.get_num_threads(), episodes // max(1, min_rows))
    return max(1, min(lanes, episodes))


def split(items: list[T], n: int) -> list[list[T]]:
    """`items` in `n` contiguous groups, in order, their sizes differing by at most one."""
    cuts = [len(items) * i // n for i in range(n + 1)]
    return [items[a:b] for a, b in zip(cuts, cuts[1:], strict=False)]


def run_in_lanes(jobs: list[Callable[[], T]]) -> list[T]:
    """Run `jobs[1:]` each in a forked child and `jobs[0]` here, every one on its share of torch's
    threads (at least one); their results in order. A child's error is raised here with its
    traceback; a child that dies is an error that says so."""
    threads = torch.get_num_threads()
    per = max(1, threads // len(jobs))
    children: list[tuple[int, int]] = []  # (pid, read end)
    try:
        for job in jobs[1:]:
            children.append(_fork(job, per))
        torch.set_num_threads(per)
        results = [jobs[0]()]
        for i in range(1, len(jobs)):
            pid, r = children[0]
            data, status = _reap(pid, r)
            children.pop(0)  # reaped: the clean-up below leaves it alone
            results.append(_result(i, pid, data, status))
        return results
    finally:
        torch.set_num_threads(threads)
        for pid, r in children:  # an error here or in a lane: the lanes not yet reaped
            _kill(pid, r)


def _fork(job: Callable[[], object], threads: int) -> tuple[int, int]:
    """`job` started in a forked child on `threads` threads: (its pid, the read end of its pipe)."""
    r, w = os.pipe()
    with warnings.catch_warnings():  # Python >= 3.12 warns of fork in a threaded process: the
        warnings.simplefilter("ignore", DeprecationWarning)  # child runs torch and the envs on
        pid = os.fork()  # threads of its own and exits without cleanup
    if pid == 0:  # the child: never returns
        os.close(r)
        code = 0
        try:
            torch.set_num_threads(threads)
            try:
                out = ("ok", job())
            except BaseException as e:  # noqa: BLE001 - every error goes to the parent
                out = ("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
            data = pickle.dumps(out)
            with os.fdopen(w, "wb") as f:
                f.write(data)
        except BaseException:  # noqa: BLE001
            code = 1
        os._exit(code)
    os.close(w)
    return pid, r


def _reap(pid: int, r: int) -> tuple[bytes, int]:
    """What child `pid` wrote to its pipe (read end `r`), once it has ended, and its wait status."""
    with os.fdopen(r, "rb") as f:
        data = f.read()
    return data, os.waitpid(pid, 0)[1]


def _result(i: int, pid: int, data: bytes, status: int) -> object:
    """Lane `i`'s result from what its process wrote."""
    if not data:
        raise RuntimeError(f"evaluation lane {i} (process {pid}) ended without a result (wait "
                           f"status {status}); rerun with eval.lanes=1 to evaluate in this "
                           "process alone")
    kind, value = pickle.loads(data)
    if kind == "error":
        raise RuntimeError(f"evaluation lane {i} (process {pid}) failed: {value}")
    return value


def _kill(pid: int, r: int) -> None:
    try:
        os.close(r)
    except OSError:  # closed by the read that failed
        pass
    try:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass
