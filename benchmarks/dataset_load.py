"""A stored dataset's load in a new process, as a trial's actor pays it: from the Minari HDF5 file
against the memory-mapped flat arrays cached under $CONDT_HOME/cache (`condt.data.store`).

    CONDT_HOME=DIR .venv/bin/python benchmarks/dataset_load.py [--dataset hopper-medium] [--reps 5]

Each load runs in a fresh Python process (imports excluded from the time), the two ways
alternating, both with the files in the OS's page cache (a first load warms it and writes the
flat cache). Prints each way's median and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys

from common import cpu_header

CHILD = """
import time
from condt.data import registry, store
if {hdf5}:
    store._flat_load = lambda *a: None
    store._flat_save = lambda *a: None
t = time.perf_counter()
ds = registry.load_dataset({name!r})
print(time.perf_counter() - t, ds.num_transitions)
"""


def load_seconds(name: str, hdf5: bool) -> tuple[float, int]:
    out = subprocess.run([sys.executable, "-c", CHILD.format(name=name, hdf5=hdf5)], check=True,
                         capture_output=True, text=True).stdout.split()
    return float(out[0]), int(out[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="hopper-medium")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    print(cpu_header())
    _, n = load_seconds(args.dataset, hdf5=False)  # warms the page cache, writes the flat cache
    times: dict[str, list[float]] = {"hdf5": [], "flat": []}
    for _ in range(args.reps):
        for way in times:
            times[way].append(load_seconds(args.dataset, hdf5=way == "hdf5")[0])
    median = {way: statistics.median(t) for way, t in times.items()}
    print(f"{args.dataset}: {n:,} transitions, median of {args.reps} new processes each")
    for way, label in (("hdf5", "the HDF5 file"), ("flat", "the flat cache")):
        print(f"  from {label:<18} {median[way]:7.3f} s")
    print(f"  HDF5 / flat: {median['hdf5'] / median['flat']:.1f}x")


if __name__ == "__main__":
    main()
