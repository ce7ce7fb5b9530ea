"""A finished trial's policy as an MLflow logged model (the ``pytorch`` flavor).

The model is a `condt.policy.Policy` (the network, its state normalisation, return scale,
context length, return buckets, dataset and target return), named ``policy`` and linked to the
trial's run as its output at the final step, so the run's page lists it under *Logged models*
and

    policy = mlflow.pytorch.load_model(f"runs:/{run_id}/policy")   # or models:/<model id>
    policy.rollout(episodes=1).returns

acts in the dataset's environment. Loading unpickles condt's classes: the `condt` package must be
importable where it is loaded. The plain checkpoint (``checkpoint/checkpoint.pt``, what a
resume reads) stays beside it. The requirements are written from the installed versions, never
inferred (inference imports the model in a subprocess and may reach the network).
"""

from __future__ import annotations

import logging
from importlib import metadata

log = logging.getLogger(__name__)
MODEL_NAME = "policy"
REQUIREMENTS = ("torch", "cloudpickle", "numpy", "gymnasium", "mujoco")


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


def log_policy(client, run_id: str, trainer, step: int, tracking_uri: str) -> str:
    """Log the trainer's model as the run's ``policy`` model; returns its ``models:/`` URI."""
    import mlflow
    import mlflow.pytorch

    from condt.policy import Policy

    logging.getLogger("mlflow.pytorch").addFilter(_NOTICE_FILTER)  # a set: added once
    if mlflow.get_tracking_uri() != tracking_uri:  # mlflow.pytorch writes through the global URI
        mlflow.set_tracking_uri(tracking_uri)
    run = client.get_run(run_id)
    cfg = trainer.cfg
    # made here, not by `log_model`, so that it lands in the run's experiment: without an active
    # run `log_model` would put it in the default experiment
    model = client.create_logged_model(
        run.info.experiment_id, name=MODEL_NAME, source_run_id=run_id, model_type="policy",
        params={"variant": cfg.variant, "dataset": cfg.dataset, "seed": str(cfg.seed),
                "fidelity": cfg.fidelity},
        tags={"mlflow.source.type": "LOCAL"})
    info = mlflow.pytorch.log_model(Policy.from_trainer(trainer), name=MODEL_NAME, model_id=model.model_id,
                                    run_id=run_id, step=step, pip_requirements=pip_requirements(),
                                    serialization_format="pickle")
    return info.model_uri
