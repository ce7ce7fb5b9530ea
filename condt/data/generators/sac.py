"""Behaviour policies for the gym datasets, trained with Stable-Baselines3's SAC (D4RL's recipe).

D4RL (Fu et al. 2020, §5 and App. C) trained one SAC learner per environment for 1M steps; the
**expert** is the trained policy, the **medium** policy a snapshot taken part-way at about a
third of the expert's return, **medium-replay** the learner's own experience until it reached the
medium level. We train with Stable-Baselines3 (2.x) SAC at its defaults (256x256 MLPs,
lr 3e-4, batch 256, one gradient step per environment step, automatic entropy) with rl-zoo's
``learning_starts`` of 10,000 for MuJoCo, on gymnasium's ``*-v5`` environments, one thread.

What a training run leaves in its work folder (``$CONDT_POLICY_WORKDIR`` or
``~/.cache/condt/sac/<env>-seed<S>``), enough to stop at any moment and go on later:

* ``snapshots/step_NNNNNNN.npz``: the actor every ``snapshot_every`` environment steps (its four
  weight matrices and biases, float32), for the medium choice and the medium-replay rollouts;
* ``log.jsonl``: one line per snapshot (step, evaluated return of the stochastic policy, mean
  and std, episodes, wall and CPU seconds so far) and one per finished training episode
  (step, return, length): the learner's own history;
* ``resume/``: SB3's model (networks, optimisers, entropy coefficient) and its replay buffer,
  written every ``resume_every`` steps and when SIGINT or SIGTERM stops the run; a new call with
  the same folder continues from there.

Resuming restores the networks, optimisers and the replay buffer, but not the random generators'
state mid-stream, so a resumed run is not bit-identical to an uninterrupted one; the committed
policies (``condt/data/policies``) are what datasets are made from, and those are fixed.

This module imports Stable-Baselines3, which only training needs; making datasets from the
stored policies (``condt.data.generators.behaviour``) runs the actor in numpy.
"""

from __future__ import annotations

import json
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from condt.settings import get_settings

ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}


@dataclass(frozen=True)
class SACSettings:
    """Stable-Baselines3 SAC's settings as we train with them (its defaults, rl-zoo's start)."""

    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (256, 256)


@dataclass(frozen=True)
class TrainPlan:
    env: str
    steps: int = 1_000_000
    seed: int = 0
    snapshot_every: int = 10_000
    resume_every: int = 50_000
    eval_episodes: int = 5


def default_workdir(env: str, seed: int = 0) -> Path:
    base = get_settings().policy_workdir or Path.home() / ".cache" / "condt" / "sac"
    return base / f"{env}-seed{seed}"


def actor_arrays(model: Any) -> dict[str, np.ndarray]:
    """The SB3 SAC actor as plain arrays: ``l0, l1`` (the latent MLP), ``mu``, ``log_std``."""
    actor = model.policy.actor
    linears = [m for m in actor.latent_pi if hasattr(m, "weight")]
    out: dict[str, np.ndarray] = {}
    for i, lin in enumerate(linears):
        out[f"l{i}_w"] = lin.weight.detach().cpu().numpy().astype(np.float32)
        out[f"l{i}_b"] = lin.bias.detach().cpu().numpy().astype(np.float32)
    for name in ("mu", "log_std"):
        lin = getattr(actor, name)
        out[f"{name}_w"] = lin.weight.detach().cpu().numpy().astype(np.float32)
        out[f"{name}_b"] = lin.bias.detach().cpu().numpy().astype(np.float32)
    return out


def _append(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()


def _evaluate(model: Any, env_id: str, episodes: int, seed: int) -> tuple[float, float]:
    import gymnasium as gym

    env = gym.make(env_id)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, r, term, trunc, _ = env.step(action)
            total += float(r)
            done = term or trunc
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def train(plan: TrainPlan, settings: SACSettings = SACSettings(), workdir: Path | None = None,
          progress: bool = True) -> Path:
    """Train (or go on training) SAC on ``plan.env`` until ``plan.steps``; returns the work folder."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    stop: list[int] = []  # a signal asked to stop: save at the next step, then end learn()
    handlers = {sig: signal.signal(sig, lambda num, _frame: stop.append(num))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    torch.set_num_threads(1)
    env_id = ENV_IDS[plan.env]
    work = Path(workdir) if workdir else default_workdir(plan.env, plan.seed)
    (work / "snapshots").mkdir(parents=True, exist_ok=True)
    log = work / "log.jsonl"
    resume = work / "resume"
    meta = {"env": plan.env, "env_id": env_id, "learner": "stable-baselines3 SAC",
            "plan": asdict(plan), "settings": asdict(settings)}
    import stable_baselines3

    meta["sb3_version"] = stable_baselines3.__version__
    (work / "meta.json").write_text(json.dumps(meta, indent=2))

    env = gym.make(env_id)
    cpu0 = time.process_time()
    if (resume / "model.zip").exists():
        model = SAC.load(resume / "model.zip", env=env, device="cpu")
        model.load_replay_buffer(resume / "replay.pkl")
        done_before = json.loads((resume / "state.json").read_text())
        start = model.num_timesteps
        print(f"resuming {plan.env} at step {start}", file=sys.stderr)
    else:
        model = SAC("MlpPolicy", env, learning_rate=settings.learning_rate,
                    buffer_size=settings.buffer_size, learning_starts=settings.learning_starts,
                    batch_size=settings.batch_size, tau=settings.tau, gamma=settings.gamma,
                    train_freq=settings.train_freq, gradient_steps=settings.gradient_steps,
                    policy_kwargs={"net_arch": list(settings.net_arch)}, seed=plan.seed,
                    device="cpu", verbose=0)
        done_before = {"cpu_s": 0.0, "wall_s": 0.0}
        start = 0
    wall0 = time.time()

    def spent() -> tuple[float, float]:
        return (done_before["wall_s"] + time.time() - wall0,
                done_before["cpu_s"] + time.process_time() - cpu0)

    from tqdm.auto import tqdm

    bar = tqdm(total=plan.steps, initial=start, desc=f"SAC {plan.env}", unit="step",
               disable=not progress, smoothing=0.05,
               mininterval=0.5 if sys.stderr.isatty() else 60.0)  # a log file: once a minute

    class Snapshots(BaseCallback):
        def _on_step(self) -> bool:
            n = self.model.num_timesteps
            bar.update(1)
            for info in self.locals.get("infos", []):
                ep = info.get("episode")
                if ep is not None:
                    _append(log, {"kind": "episode", "step": n, "return": float(ep["r"]),
                                  "length": int(ep["l"])})
            if n % plan.snapshot_every == 0:
                np.savez(work / "snapshots" / f"step_{n:07d}.npz", **actor_arrays(self.model))
                mean, std = _evaluate(self.model, env_id, plan.eval_episodes, seed=10_000 + n)
                wall, cpu = spent()
                _append(log, {"kind": "snapshot", "step": n, "eval_return": mean,
                              "eval_std": std, "episodes": plan.eval_episodes,
                              "wall_s": round(wall, 1), "cpu_s": round(cpu, 1)})
                bar.set_postfix_str(f"return {mean:.0f} ± {std:.0f}", refresh=False)
                if not sys.stderr.isatty():  # a log file: one line per snapshot
                    print(f"{plan.env}: step {n}/{plan.steps} return {mean:.0f} ± {std:.0f} "
                          f"({(time.process_time() - cpu0) / max(n - start, 1) * 1e3:.1f} "
                          "ms/step cpu)", file=sys.stderr, flush=True)
            if n % plan.resume_every == 0 or stop:
                save_resume(self.model)
            if stop:
                bar.write(f"{plan.env}: stopped at step {n}, training state saved in {resume}; "
                          "the same command goes on from there")
                return False
            return True

    def save_resume(m: Any) -> None:
        tmp = work / "resume.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        m.save(tmp / "model.zip")
        m.save_replay_buffer(tmp / "replay.pkl")
        wall, cpu = spent()
        (tmp / "state.json").write_text(json.dumps({"step": m.num_timesteps, "wall_s": wall,
                                                    "cpu_s": cpu}))
        old = work / "resume.old"
        shutil.rmtree(old, ignore_errors=True)
        if resume.exists():
            resume.rename(old)
        tmp.rename(resume)
        shutil.rmtree(old, ignore_errors=True)

    remaining = plan.steps - start
    if remaining > 0:
        try:
            model.learn(total_timesteps=remaining, callback=Snapshots(), reset_num_timesteps=False)
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
        if not stop:
            save_resume(model)
    bar.close()
    env.close()
    return work


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("env", choices=sorted(ENV_IDS))
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", type=Path)
    a = p.parse_args(argv)
    train(TrainPlan(env=a.env, steps=a.steps, seed=a.seed), workdir=a.workdir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
