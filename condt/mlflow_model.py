"""A finished trial's policy as an MLflow logged model: the ``pytorch`` flavor, and a pyfunc
flavour with a signature that MLflow can serve.

The model is a `condt.policy.Policy` (the network, its state normalisation, return scale,
context length, return buckets, dataset and target return), named ``policy`` and linked to the
trial's run as its output at the final step, so the run's page lists it under *Logged models*
and

    policy = mlflow.pytorch.load_model(f"runs:/{run_id}/policy")   # or models:/<model id>
    policy.rollout(episodes=1).returns

acts in the dataset's environment, while

    model = mlflow.pyfunc.load_model(f"runs:/{run_id}/policy")
    model.predict({"states": s, "actions": a, "returns_to_go": g, "timesteps": t})

takes a batch of Decision Transformer contexts as arrays (raw states (B, T, *S), the actions
taken (B, T, A), or (B, T) ids, the returns still to get (B, T) and the timesteps (B, T)) and
returns the next action of each: `Policy.act`, (B, A), or (B,) ids for discrete actions. The
signature says so (`signature`), so ``mlflow models serve -m runs:/<id>/policy --env-manager
local`` answers ``POST /invocations`` with ``{"inputs": {"states": ..., ...}}``.

How the two flavours share one model directory: `mlflow.pytorch.save_model` writes the network
and its ``pytorch`` flavour, then the ``python_function`` flavour is pointed at this module
(``loader_module``, MLflow's documented interface for custom flavours: `_load_pyfunc`), whose
loader reads the same directory back with `mlflow.pytorch.load_model`.

Loading unpickles condt's classes: the `condt` package must be importable where it is loaded
(or served). The plain checkpoint (``checkpoint/checkpoint.pt``, what a resume reads) stays
beside it. The requirements are written from the installed versions, never inferred (inference
imports the model in a subprocess and may reach the network).
"""

from __future__ import annotations

import logging
import os
from importlib import metadata
from typing import Any

import numpy as np

from condt import mlflow_names as names

log = logging.getLogger(__name__)
REQUIREMENTS = ("torch", "cloudpickle", "numpy", "gymnasium", "mujoco")
INPUTS = ("states", "actions", "returns_to_go", "timesteps")


def pip_requirements() -> list[str]:
    """``name==version`` of each package the policy needs that is installed here."""
    out = []
    for name in REQUIREMENTS:
        try:
            out.append(f"{name}=={metadata.version(name).split('+')[0]}")
        except metadata.PackageNotFoundError:
            continue
    return out


class _NoPickleNotice(logging.Filter):
    """Drops mlflow.pytorch's notice that pickled models run code when loaded: true of every
    checkpoint too, and said on every trial."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Saving pytorch model by Pickle" not in record.getMessage()


_NOTICE_FILTER = _NoPickleNotice()


def signature(policy):
    """The pyfunc signature: the DT context in (any batch, any context length; the last
    `context_length` steps are used), the next action out."""
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Schema, TensorSpec

    model = policy.model
    states = TensorSpec(np.dtype(np.uint8 if policy.inputs.frames else np.float32),
                        (-1, -1, *model.state_shape), "states")
    if model.discrete:
        actions = TensorSpec(np.dtype(np.int64), (-1, -1), "actions")
        action = TensorSpec(np.dtype(np.int64), (-1,), "action")
    else:
        actions = TensorSpec(np.dtype(np.float32), (-1, -1, model.act_dim), "actions")
        action = TensorSpec(np.dtype(np.float32), (-1, model.act_dim), "action")
    inputs = Schema([states, actions, TensorSpec(np.dtype(np.float32), (-1, -1), "returns_to_go"),
                     TensorSpec(np.dtype(np.int64), (-1, -1), "timesteps")])
    return ModelSignature(inputs=inputs, outputs=Schema([action]))


class _Flavour:
    """What `mlflow.models.Model.log` saves the model with (its ``flavor`` argument)."""

    @staticmethod
    def save_model(path: str, mlflow_model, policy, requirements: list[str]) -> None:
        save_policy(policy, path, mlflow_model=mlflow_model, requirements=requirements)


def save_policy(policy, path: str, mlflow_model=None, requirements: list[str] | None = None) -> None:
    """Write `policy` as an MLflow model directory at `path`: the ``pytorch`` flavour and this
    module's pyfunc flavour, with the signature."""
    import mlflow.pyfunc
    import mlflow.pytorch
    from mlflow.models import Model

    mlflow_model = mlflow_model if mlflow_model is not None else Model()
    requirements = pip_requirements() if requirements is None else requirements
    mlflow.pytorch.save_model(policy, path, mlflow_model=mlflow_model, signature=signature(policy),
                              pip_requirements=requirements, serialization_format="pickle")
    env = mlflow_model.flavors["python_function"].get("env")
    mlflow.pyfunc.add_to_model(mlflow_model, loader_module=__name__,
                               **({"conda_env": env["conda"], "python_env": env["virtualenv"]}
                                  if isinstance(env, dict) else {}))
    mlflow_model.save(os.path.join(path, "MLmodel"))


class PolicyPredictor:
    """The pyfunc model: `predict` is `Policy.act` on the signature's named arrays."""

    def __init__(self, policy) -> None:
        self.policy = policy.eval()

    def predict(self, model_input: dict[str, np.ndarray], params: dict[str, Any] | None = None) -> np.ndarray:
        if not isinstance(model_input, dict) or set(INPUTS) - set(model_input):
            got = sorted(model_input) if isinstance(model_input, dict) else type(model_input).__name__
            raise ValueError(f"the policy takes a dict of arrays {list(INPUTS)}, got {got}")
        return self.policy.act(*(np.asarray(model_input[k]) for k in INPUTS))

    def get_raw_model(self):
        return self.policy


def _load_pyfunc(path: str, model_config: dict[str, Any] | None = None) -> PolicyPredictor:
    """MLflow's pyfunc loader (``loader_module``): `path` is the model directory."""
    import mlflow.pytorch

    return PolicyPredictor(mlflow.pytorch.load_model(path))


def log_policy(client, run_id: str, trainer, step: int, tracking_uri: str) -> str:
    """Log the trainer's model as the run's ``policy`` model; returns its ``models:/`` URI."""
    import mlflow
    from mlflow.models import Model

    from condt.policy import Policy

    logging.getLogger("mlflow.pytorch").addFilter(_NOTICE_FILTER)  # a set: added once
    if mlflow.get_tracking_uri() != tracking_uri:  # Model.log writes through the global URI
        mlflow.set_tracking_uri(tracking_uri)
    run = client.get_run(run_id)
    cfg = trainer.cfg
    # made here, not by `Model.log`, so that it lands in the run's experiment: without an active
    # run it would go to the default experiment
    model = client.create_logged_model(
        run.info.experiment_id, name=names.POLICY_MODEL, source_run_id=run_id, model_type="policy",
        params={names.VARIANT: cfg.variant, names.DATASET: cfg.dataset, names.SEED: str(cfg.seed),
                names.FIDELITY: cfg.fidelity},
        tags={names.MLFLOW_SOURCE_TYPE: "LOCAL"})
    info = Model.log(artifact_path=None, name=names.POLICY_MODEL, flavor=_Flavour,
                     policy=Policy.from_trainer(trainer), requirements=pip_requirements(),
                     model_id=model.model_id, run_id=run_id, step=step)
    return info.model_uri
