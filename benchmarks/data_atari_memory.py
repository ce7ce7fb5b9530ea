"""Memory of the Atari store: bytes per transition in RAM and on disk, projected for 500k.

    .venv/bin/python benchmarks/data_atari_memory.py [--transitions 50000]

Builds a synthetic DQN-replay directory in the dopamine layout (2 checkpoints, Atari-like sparse
frames), then, each in a fresh process so peak RSS is clean:
  import  — `read_dqn_replay` (streaming, chunked decompression) + `save_dataset` to Minari;
  load    — `registry.load_dataset("breakout")` from the Minari store.
Reports the in-memory dataset's bytes per transition (all arrays, derived ones included), the
peak RSS above the interpreter's baseline, disk bytes per transition, and the 500k projection
against the 4 GB budget (the reference loader needs about 14 GB).
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import cpu_header

GB = 1024**3


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_replay(logs: Path, frames_per_ckpt: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    logs.mkdir(parents=True, exist_ok=True)
    for ckpt in range(2):
        term = np.zeros(frames_per_ckpt, dtype=np.uint8)
        ends = np.cumsum(rng.integers(300, 900, frames_per_ckpt // 300))
        term[ends[ends < frames_per_ckpt]] = 1  # episodes of 300-900 steps
        obs_path = logs / f"$store$_observation_ckpt.{ckpt}.gz"
        with gzip.open(obs_path, "wb", compresslevel=1) as f:
            header = {"descr": "|u1", "fortran_order": False, "shape": (frames_per_ckpt, 84, 84)}
            np.lib.format.write_array_header_1_0(f, header)
            for lo in range(0, frames_per_ckpt, 4096):
                n = min(4096, frames_per_ckpt - lo)
                block = np.zeros((n, 84, 84), dtype=np.uint8)
                block[:, 70:74, :] = 142  # a paddle-like band, plus a few moving pixels
                idx = rng.integers(0, 84 * 84, size=(n, 40))
                block.reshape(n, -1)[np.arange(n)[:, None], idx] = 200
                f.write(block.tobytes())
        for key, arr in (("action", rng.integers(0, 4, frames_per_ckpt).astype(np.int32)),
                         ("reward", rng.choice([0.0, 1.0], frames_per_ckpt,
                                               p=[0.95, 0.05]).astype(np.float32)),
                         ("terminal", term)):
            with gzip.open(logs / f"$store$_{key}_ckpt.{ckpt}.gz", "wb", compresslevel=1) as f:
                np.save(f, arr, allow_pickle=False)


def dataset_bytes(ds) -> int:
    arrays = [ds.observations, ds.actions, ds.rewards, ds.terminals, ds.returns_to_go, ds.timesteps,
              ds.episode_index, ds.episode_starts, ds.episode_lengths]
    if ds.final_observations is not None:
        arrays.append(ds.final_observations)
    return int(sum(a.nbytes for a in arrays))


def phase(which: str, replay: str, transitions: int) -> dict:
    base = rss_mb()
    t0 = time.perf_counter()
    if which == "import":
        from condt.data.sources.dqn_replay import read_dqn_replay
        from condt.data.store import save_dataset

        ds = read_dqn_replay(replay, "breakout", transitions=transitions, progress=False)
        after_read = rss_mb()
        save_dataset(ds)
        extra = {"peak_rss_after_read_mb": round(after_read - base, 1)}
    else:
        from condt.data.registry import load_dataset

        ds = load_dataset("breakout")
        extra = {}
    return {"phase": which, "seconds": round(time.perf_counter() - t0, 1),
            "transitions": ds.num_transitions, "dataset_bytes": dataset_bytes(ds),
            "peak_rss_above_baseline_mb": round(rss_mb() - base, 1), **extra}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--phase", choices=["import", "load"])
    parser.add_argument("--replay")
    args = parser.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args.replay, args.transitions)))
        return
    print(cpu_header(), file=sys.stderr, flush=True)  # which CPU gave the numbers
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "CONDT_HOME": str(Path(tmp) / "home")}
        env.pop("MINARI_DATASETS_PATH", None)
        logs = Path(tmp) / "Breakout" / "1" / "replay_logs"
        per_ckpt = min(100_000, args.transitions // 2 + 2_000)
        t0 = time.perf_counter()
        make_replay(logs, per_ckpt)
        print(f"synthetic dopamine dir: 2 checkpoints x {per_ckpt} frames "
              f"[{time.perf_counter() - t0:.1f} s]")
        rows = []
        for which in ("import", "load"):
            out = subprocess.run([sys.executable, __file__, "--phase", which, "--replay", str(tmp),
                                  "--transitions", str(args.transitions)], env=env,
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]))
        disk = sum(p.stat().st_size for p in (Path(tmp) / "home" / "datasets").rglob("*") if p.is_file())
        n = rows[-1]["transitions"]
        per = rows[-1]["dataset_bytes"] / n
        peak = max(r["peak_rss_above_baseline_mb"] for r in rows) * 1024**2 / n
        print(f"in-memory dataset: {per:.0f} bytes/transition -> {per * 500_000 / GB:.2f} GiB for 500k")
        print(f"peak RSS above baseline: {peak:.0f} bytes/transition -> {peak * 500_000 / GB:.2f} GiB "
              f"for 500k (budget 4 GB; reference loader ~14 GB)")
        print(f"Minari store on disk: {disk / n:.0f} bytes/transition -> {disk / n * 500_000 / GB:.2f} "
              f"GiB for 500k (raw uint8, lossless)")


if __name__ == "__main__":
    main()
