"""Adroit 75/25 mixes (paper App. 2) made here: a **stand-in**, clearly labelled as such.

The paper mixes 3750 trajectories of D4RL's ``cloned`` set (behaviour cloning on human demos)
with 1250 of its ``expert`` set (a DAPG policy). Neither can be made on this machine: there are no
human demonstrations and no DAPG expert. When the real Minari datasets ``D4RL/<task>/cloned-vN``
and ``D4RL/<task>/expert-vN`` are in the local store the registry builds the real mix from them
(`condt.data.registry`); otherwise this generator makes a stand-in of the same shape:

* **expert stand-in**: the best policy of an ARS linear-policy learner on gymnasium-robotics
  ``AdroitHand<Task>-v1`` (dense reward; Pen with ``max_episode_steps=100``);
* **BC stand-in**: the learner's snapshot whose return is closest to half-way between the untrained
  policy and that expert, rolled out with extra action noise (imitation error);
* mixed 75/25 by episodes, like the paper.

These policies are far weaker than D4RL's; the dataset's ``source`` is
``generated:adroit-standin-ars-seedS``, its metadata carries ``stand_in: true``, and every listing
shows it, so no result made with it can pass for the paper's data.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from condt.data.catalog import DatasetSpec
from condt.data.generators.ars import RolloutPool
from condt.data.generators.mujoco import behaviour_policies, to_dataset
from condt.data.trajectories import OfflineDataset

MIX = (0.75, 0.25)  # cloned, expert (3750 / 1250 of 5000)
BC_FRACTION = 0.5
BC_EXTRA_NOISE = 0.1


def generate_adroit(spec: DatasetSpec, transitions: int, seed: int, progress: bool = True,
                    workers: int | None = None, action_noise: float = 0.05,
                    **budget: Any) -> OfflineDataset:
    episodes_total = max(2, transitions // spec.max_ep_len)
    n_bc = int(round(MIX[0] * episodes_total))
    n_expert = episodes_total - n_bc
    with RolloutPool(spec.env_id, env_kwargs=spec.env_kwargs, max_steps=spec.max_ep_len,
                     workers=workers) as pool:
        pol = behaviour_policies(spec, seed, pool, action_noise, progress=progress,
                                 fraction=BC_FRACTION, from_start=True, **budget)
        data_seed = seed * 7919 + 3
        # Adroit episodes never terminate early: n episodes = n * max_ep_len steps
        bc = pool.collect(pol.medium, n_bc * spec.max_ep_len, data_seed,
                          action_noise + BC_EXTRA_NOISE, desc="BC stand-in rollouts",
                          progress=progress)
        expert = pool.collect(pol.expert, n_expert * spec.max_ep_len, data_seed + 1, action_noise,
                              desc="expert stand-in rollouts", progress=progress)
    ret = lambda eps: float(np.mean([e.ret for e in eps])) if eps else None  # noqa: E731
    metadata = {
        "generator": "adroit-standin-ars",
        "stand_in": True,
        "stand_in_note": ("NOT the paper's D4RL cloned/expert data: ARS linear policies stand in "
                          "for the BC and DAPG-expert sources; import D4RL/<task>/cloned-v2 and "
                          "expert-v2 into the Minari store for the real mix"),
        "seed": seed,
        "transitions_requested": transitions,
        "mix_episodes": {"cloned": len(bc), "expert": len(expert)},
        "policy_returns": {"expert": pol.expert_return, "bc_stand_in": pol.medium_return,
                           "expert_rollouts": ret(expert), "bc_rollouts": ret(bc)},
        "behaviour": pol.info,
        "env_kwargs": dict(spec.env_kwargs),
        "description": (f"STAND-IN {spec.name} 75/25 mix: ARS expert and a half-trained, noisier "
                        f"snapshot for BC on {spec.env_id}, seed {seed}"),
    }
    return to_dataset(spec, bc + expert, f"generated:adroit-standin-ars-seed{seed}", metadata)

