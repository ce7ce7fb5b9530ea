"""What the scripts in benchmarks/ share: the tests' small real dataset, interleaved timing, and
the CPU header every script prints (`cpu_header`: model, ISA flags, bf16/AMX support, which
linear kernel each dtype runs; `condt.models.fast.capability`).

`rollout_dataset` lives in tests/small_datasets.py (the tests make their datasets with it); a
benchmark imports it from here:

    from common import interleaved, rollout_dataset

That file is loaded by its path rather than by putting tests/ on `sys.path`: tests/ holds folders
named like the packages (tests/condt, tests/service, ...), which would shadow them.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

SMALL_DATASETS = Path(__file__).resolve().parents[1] / "tests" / "small_datasets.py"


def _small_datasets() -> ModuleType:
    """tests/small_datasets.py as the module `small_datasets` (the one already imported, under
    pytest)."""
    if "small_datasets" in sys.modules:
        return sys.modules["small_datasets"]
    spec = importlib.util.spec_from_file_location("small_datasets", SMALL_DATASETS)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {SMALL_DATASETS}")
    module = importlib.util.module_from_spec(spec)
    sys.modules["small_datasets"] = module
    spec.loader.exec_module(module)
    return module


rollout_dataset = _small_datasets().rollout_dataset


def cpu_info() -> dict[str, Any]:
    """This CPU as the fast path sees it, for a benchmark's JSON."""
    from condt.models.fast import capability

    cap = capability.probe()
    return {"model": cap.model, "isa": cap.isa, "flags": cap.isa_flags, "bf16_native": cap.bf16_native,
            "amx": cap.isa == "avx512_amx", "fused_linear": dict(cap.fused_linear),
            "onednn_max_cpu_isa": cap.onednn_cap}


def host_steadiness(seconds: float = 10.0, n: int = 1024, calls: int = 5) -> dict[str, float]:
    """How steady this host's speed is: fp32 GFLOP/s of `calls` n x n x n products (oneDNN's
    linear where this CPU runs it, else `mm`; about 35 ms on 2 cores) sampled back to back for
    `seconds`, on all of torch's threads. A quiet machine keeps its samples within a few percent;
    a virtual machine beside busy neighbours does not, and a figure judged within 1.1x of a limit
    measured at another moment then passes or fails with the host. Returns the samples' min,
    p10, median, p90, max and spread (p90 / p10)."""
    import statistics

    import torch

    from condt.models.fast.linear import linear

    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        linear(a, b)
    samples: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(samples) < 10:
        t0 = time.perf_counter()
        for _ in range(calls):
            linear(a, b)
        samples.append(2 * n ** 3 * calls / (time.perf_counter() - t0) / 1e9)
    xs = sorted(samples)
    p10, p90 = xs[len(xs) // 10], xs[(9 * len(xs)) // 10]
    return {"samples": len(xs), "min": xs[0], "p10": p10, "median": statistics.median(xs), "p90": p90,
            "max": xs[-1], "spread": p90 / p10}


def steadiness_line(s: dict[str, float], when: str) -> str:
    """`host_steadiness`'s result in one line."""
    return (f"host steadiness {when}: {s['samples']:.0f} samples of fp32 matmul GFLOP/s, "
            f"p10 {s['p10']:.0f} / median {s['median']:.0f} / p90 {s['p90']:.0f} "
            f"(min {s['min']:.0f}, max {s['max']:.0f}): p90 / p10 = {s['spread']:.2f}")


def cpu_header() -> str:
    """One line for a benchmark's header: which CPU gave its numbers."""
    from condt.models.fast import capability

    return capability.probe().describe()


def cpu_short() -> str:
    """The CPU in a few words, for every figure's row: model, ISA (and oneDNN's cap, if set)."""
    from condt.models.fast import capability

    cap = capability.probe()
    return f"{cap.model} ({cap.isa}" + (f", oneDNN capped at {cap.onednn_cap})" if cap.onednn_cap else ")")


def add_fast_path_overrides(parser: argparse.ArgumentParser) -> None:
    """The fast path's overrides (`condt.models.fast.capability`) as options: to compare a figure
    with the path this CPU would not take by itself."""
    parser.add_argument("--bf16-linear", choices=("fast", "plain"), default="fast",
                        help="plain: PyTorch's own bf16 F.linear on any CPU (default: the fast "
                             "path's choice for this CPU)")
    parser.add_argument("--input-grad", choices=("auto", "onednn", "aten"), default="auto",
                        help="the fp32 linear's input gradient g.W from oneDNN or ATen's matmul "
                             "on any CPU (default: the CPU probe's choice)")
    parser.add_argument("--weight-grad", choices=["auto", "onednn", "aten"], default="auto",
                        help="the fp32 linear's weight gradient g^T.x from oneDNN's backward-weights "
                             "primitive or ATen's matmul on any CPU (default: the CPU probe's choice)")


def apply_fast_path_overrides(args: argparse.Namespace) -> None:
    """What `add_fast_path_overrides`'s options ask for, before anything is timed."""
    from condt.models.fast import capability

    capability.FAST_BF16_LINEAR = args.bf16_linear == "fast"
    capability.ONEDNN_INPUT_GRAD = {"auto": None, "onednn": True, "aten": False}[args.input_grad]
    capability.ONEDNN_WEIGHT_GRAD = {"auto": None, "onednn": True, "aten": False}[args.weight_grad]
    capability.reset()


def bf16_supported() -> bool:
    """Whether this CPU runs bf16 figures: oneDNN's fused bf16 linear and native bf16
    instructions (elsewhere bf16 is slower than fp32: no speed figure)."""
    from condt.models.fast import capability

    cap = capability.probe()
    return cap.fused_linear.get("bfloat16", False) and cap.bf16_native


def interleaved(fns: dict[str, Callable[[], Any]], reps: int, inner: int,
                warmup: int = 3) -> dict[str, list[float]]:
    """Seconds per call of each fn, one number per repetition; within a repetition every fn
    runs `inner` times in turn, so a slow spell of the machine hits all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            out[k].append((time.perf_counter() - t0) / inner)
    return out
