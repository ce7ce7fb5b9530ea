"""Gymnasium environments for the three domains, made the same way for data and evaluation."""

from __future__ import annotations

import threading

import gymnasium as gym

from condt.data.catalog import DatasetSpec


def register_envs(env_id: str) -> None:
    """Import the package that registers `env_id` (ale-py, gymnasium-robotics) if needed."""
    if env_id.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
    elif env_id.startswith("AdroitHand"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the Dense-reward notice at import (not used here)
            import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)


def make_env(spec: DatasetSpec, frame_stack: int = 1, noop_max: int = 0, **kwargs: object) -> gym.Env:
    """The environment of a dataset, with the paper's settings.

    Atari (App. 2): a frameskip=1 base env without sticky actions, then `AtariPreprocessing`
    (frame-skip 4 with max-pooling, 84x84 grayscale; gymnasium needs the base env unskipped),
    giving single uint8 frames; `frame_stack=4` adds `FrameStackObservation` (evaluation; the
    datasets store single frames and stack at sample time). `noop_max` random no-ops at reset
    (the DT evaluation uses up to 30; generation uses none). Adroit Pen: max_episode_steps=100
    (D4RL/Minari; gymnasium-robotics registers 200). Other `spec.env_kwargs` and `kwargs` go to
    `gym.make`.
    """
    register_envs(spec.env_id)
    if spec.domain == "atari":
        from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

        base = gym.make(spec.env_id, frameskip=1, repeat_action_probability=0.0,
                        full_action_space=False, **kwargs)
        env = AtariPreprocessing(base, noop_max=noop_max, frame_skip=4, screen_size=84,
                                 grayscale_obs=True, terminal_on_life_loss=False)
        return FrameStackObservation(env, frame_stack) if frame_stack > 1 else env
    return gym.make(spec.env_id, **{**spec.env_kwargs, **kwargs})


# -- envs kept between evaluations -------------------------------------------------------------
# A gym locomotion env parses its MuJoCo XML when it is made: 50 Hopper envs took 77 ms of a
# 2.3 s evaluation lane here (benchmarks/eval_profile.py), paid again at every evaluation of a
# run. `reset(seed=...)` restores everything an episode reads (MuJoCo's data, the env's random
# generator, the time limit's count), so an env given back after one evaluation plays the next
# one's episode exactly as a new env would (tests/condt/test_evaluate.py). Only the gym domain is
# pooled: Atari's and Adroit's envs are larger and their evaluations fewer.
POOL_MAX_ENVS = 256  # per kind of env
POOL_MAX_KINDS = 4  # kinds (env id and arguments); the oldest kind's envs are closed first
_POOL: dict[str, list[gym.Env]] = {}
_POOL_LOCK = threading.Lock()


def _pool_key(spec: DatasetSpec, kwargs: dict[str, object]) -> str | None:
    if spec.domain != "gym":
        return None
    return repr((spec.env_id, sorted({**spec.env_kwargs, **kwargs}.items(), key=lambda kv: kv[0])))


def take_envs(spec: DatasetSpec, n: int, **kwargs: object) -> list[gym.Env]:
    """`n` envs as `make_env(spec, **kwargs)` makes them, reusing those that earlier calls gave
    back (`give_back`); the caller resets each with its seed before use."""
    key = _pool_key(spec, kwargs)
    envs: list[gym.Env] = []
    if key is not None:
        with _POOL_LOCK:
            free = _POOL.get(key, [])
            envs = [free.pop() for _ in range(min(n, len(free)))]
    return envs + [make_env(spec, **kwargs) for _ in range(n - len(envs))]  # type: ignore[arg-type]


def give_back(spec: DatasetSpec, envs: list[gym.Env], **kwargs: object) -> None:
    """Keep `envs` (made by `take_envs` with the same arguments) for a later call, up to
    `POOL_MAX_ENVS` of their kind; close the rest, and every env of a kind outside the pool."""
    key = _pool_key(spec, kwargs)
    closing: list[gym.Env] = list(envs)
    if key is not None:
        with _POOL_LOCK:
            free = _POOL.pop(key, [])  # re-inserted: the newest kind
            room = max(0, POOL_MAX_ENVS - len(free))
            free.extend(closing[:room])
            closing = closing[room:]
            _POOL[key] = free
            while len(_POOL) > POOL_MAX_KINDS:
                closing += _POOL.pop(next(iter(_POOL)))
    for env in closing:
        env.close()


def pooled(spec: DatasetSpec, **kwargs: object) -> int:
    """How many envs of this kind the pool holds now."""
    key = _pool_key(spec, kwargs)
    with _POOL_LOCK:
        return len(_POOL.get(key, [])) if key is not None else 0
