"""A trained Decision Transformer as a policy: the model plus what acting with it needs.

A `Policy` holds the network, the state normalisation of its training data, the return scale,
the context length, the return buckets (DT+Rot), the dataset's name (which names the
environment) and the evaluation target return. It is what a trial logs as its MLflow model
(`condt.mlflow_model`), so that

    policy = mlflow.pytorch.load_model("runs:/<run id>/policy")
    policy.rollout(episodes=1)          # an EvalResult: returns, lengths, normalized scores

gives back a working policy without the run's config, dataset or checkpoint. `forward` is the
network's own forward for the last step of a context window (the action or the action logits);
`act` takes the context as the environment gives it (raw states and returns-to-go) and returns
the next action, as MLflow's pyfunc flavour serves it (`condt.mlflow_model`).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from condt.evaluate import EvalResult, PolicyInputs, evaluate


class Policy(nn.Module):
    def __init__(self, model: nn.Module, inputs: PolicyInputs, dataset: str, target_return: float,
                 deterministic: bool = True, config: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.model = model
        self.inputs = inputs
        self.dataset = dataset
        self.target_return = float(target_return)
        self.deterministic = bool(deterministic)  # greedy actions (gym) or sampled (Atari)
        self.config = config or {}  # the trial's resolved RunConfig, as JSON

    @classmethod
    def from_trainer(cls, trainer) -> Policy:
        """The trainer's current model (a CPU copy, in eval mode) with its acting inputs."""
        from condt.config import uses_rotation

        cfg, ds = trainer.cfg, trainer.ds
        inputs = PolicyInputs(ds.state_mean.copy(), ds.state_std.copy(), cfg.train.state_norm_eps,
                              cfg.train.rtg_scale, cfg.model.context_length, cfg.model.max_ep_len,
                              frames=ds.frame_stack > 1,
                              bucket_edges=(trainer.bucket_edges.copy()
                                            if uses_rotation(cfg.variant) else None))
        model = copy.deepcopy(trainer.model).cpu().eval()
        return cls(model, inputs, cfg.dataset, cfg.eval.target_return,
                   cfg.eval.deterministic is not False, cfg.model_dump(mode="json"))

    def forward(self, states: torch.Tensor, actions: torch.Tensor, returns_to_go: torch.Tensor,
                timesteps: torch.Tensor, buckets: torch.Tensor | None = None) -> torch.Tensor:
        """The predicted action (continuous) or action logits (discrete) for the last step of
        each window: (B, act_dim). Inputs as `DecisionTransformer.forward` takes them: states
        normalised with `inputs.state_mean`/`state_std`, returns-to-go divided by
        `inputs.rtg_scale`."""
        return self.model(states, actions, returns_to_go, timesteps, mask=None, buckets=buckets,
                          last_only=True)

    @torch.no_grad()
    def model_inputs(self, states: np.ndarray, actions: np.ndarray, returns_to_go: np.ndarray,
                     timesteps: np.ndarray) -> dict[str, torch.Tensor | None]:
        """Raw contexts as `forward` takes them, made as the evaluation makes its windows: the
        last `context_length` steps; states normalised with the training data's statistics
        (frame stacks stay uint8); returns-to-go divided by `rtg_scale` (DT+Rot: bucketed from the
        raw values); timesteps clamped to the timestep table."""
        from condt.buckets import assign_buckets

        inp, K = self.inputs, self.inputs.context_length
        states, actions = np.asarray(states)[:, -K:], np.asarray(actions)[:, -K:]
        returns_to_go, timesteps = np.asarray(returns_to_go)[:, -K:], np.asarray(timesteps)[:, -K:]
        device = next(self.model.parameters()).device
        x = torch.as_tensor(states, device=device)
        if inp.frames:
            x = x.to(torch.uint8)
        else:
            mean = torch.as_tensor(inp.state_mean, device=device)
            x = (x.float() - mean) / torch.as_tensor(inp.state_std + inp.state_eps, device=device)
        a = torch.as_tensor(actions, device=device)
        a = a.long() if self.model.discrete else a.float()
        rtg = torch.as_tensor(returns_to_go.astype(np.float64) / inp.rtg_scale, dtype=torch.float32,
                              device=device)
        ts = torch.as_tensor(np.minimum(timesteps.astype(np.int64), inp.max_ep_len - 1), device=device)
        buckets = (torch.as_tensor(assign_buckets(returns_to_go, inp.bucket_edges), device=device)
                   if inp.bucket_edges is not None else None)
        return {"states": x, "actions": a, "returns_to_go": rtg, "timesteps": ts, "buckets": buckets}

    @torch.no_grad()
    def act(self, states: np.ndarray, actions: np.ndarray, returns_to_go: np.ndarray,
            timesteps: np.ndarray) -> np.ndarray:
        """The next action of each of B contexts of raw steps: states (B, T, *S) as the
        environment gave them, the actions taken (B, T, A) or (B, T) ids, whatever the last step
        holds (the one being chosen: the prediction never sees it), the returns still to get
        (B, T) in the environment's units and the steps' timesteps (B, T). Continuous: (B, A)
        float32; discrete: (B,) the most likely action's id."""
        was = self.training
        self.eval()
        try:
            out = self(**self.model_inputs(states, actions, returns_to_go, timesteps)).float()
        finally:
            self.train(was)
        if self.model.discrete:
            return out.argmax(-1).cpu().numpy().astype(np.int64)
        return out.cpu().numpy().astype(np.float32)

    def rollout(self, episodes: int = 1, seed: int = 0, target_return: float | None = None,
                max_steps: int | None = None, device: str = "cpu") -> EvalResult:
        """`episodes` episodes in the dataset's environment (seeds ``seed * 10_000 + i``), acting
        as the trial's evaluation did (greedy, or sampled for Atari), conditioned on
        `target_return` (default: the one the trial was evaluated with)."""
        from condt.data.catalog import get_spec, normalized_score

        self.to(device)
        return evaluate(self.model, get_spec(self.dataset), self.inputs, episodes,
                        self.target_return if target_return is None else target_return, seed=seed,
                        deterministic=self.deterministic, max_steps=max_steps,
                        normalize=lambda r: normalized_score(self.dataset, r), device=device)
