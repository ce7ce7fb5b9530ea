"""Gymnasium environments for the three domains, made the same way for data and evaluation."""

from __future__ import annotations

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
