"""Gymnasium environments for the three domains, made the same way for data and evaluation."""

from __future__ import annotations

import gymnasium as gym

from condt.data.catalog import DatasetSpec


def make_env(spec: DatasetSpec, max_episode_steps: int | None = None) -> gym.Env:
    """The evaluation environment of a dataset.

    Atari follows the paper's App. 2: frame-skip 4, no sticky actions, 84x84 grayscale, a stack of
    4 frames (gymnasium's AtariPreprocessing needs a frameskip=1 base env; it does the skipping).
    Pen uses max_episode_steps=100 as in D4RL (gymnasium-robotics registers 200).
    """
    if spec.domain == "atari":
        import ale_py

        gym.register_envs(ale_py)
        env = gym.make(spec.env_id, frameskip=1, repeat_action_probability=0.0,
                       max_episode_steps=max_episode_steps)
        env = gym.wrappers.AtariPreprocessing(env, frame_skip=4, screen_size=84, grayscale_obs=True,
                                              noop_max=30, terminal_on_life_loss=False)
        return gym.wrappers.FrameStackObservation(env, 4)
    if spec.domain == "adroit":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        return gym.make(spec.env_id, max_episode_steps=max_episode_steps or spec.max_ep_len)
    extra = {k: v for k, v in spec.env_kwargs.items() if k != "max_episode_steps"}
    return gym.make(spec.env_id, max_episode_steps=max_episode_steps or spec.max_ep_len, **extra)
