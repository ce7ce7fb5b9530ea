"""The names a trial's MLflow run is written with and read back by: metrics and tags.

In the spirit of MLflow's own ``mlflow.utils.mlflow_tags``: one module of constants, so the
writer (`condt.tracking`, the training loop, the evaluation) and the readers (the service's
`mlflow_reader` and results, the dashboard) cannot drift apart. Plain strings, no imports.
"""

from __future__ import annotations

# -- metrics ------------------------------------------------------------------------------------
LOSS_DT = "loss/dt"  # Eq. 1, the action loss
LOSS_CONTRASTIVE = "loss/contrastive"  # Eq. 2 / Eq. 4 / NT-Xent
SIMILARITY_POSITIVE = "similarity/positive"  # Fig. 3
SIMILARITY_NEGATIVE = "similarity/negative"
EVAL_RETURN = "eval/return_mean"  # mean episode return of one evaluation
EVAL_RETURN_STD = "eval/return_std"
EVAL_NORMALIZED = "eval/normalized_mean"  # D4RL-normalised (x100)
PROBE_STATE_R2 = "probe/state_r2"  # the state-information probe (docs/fidelity.md)
PROBE_ACTION_R2 = "probe/action_r2"
PROBE_ACTION_ACC = "probe/action_acc"
PROBE_RETURN_R2 = "probe/return_r2"
TIME_TRAIN = "time/train_seconds"  # logged once, at the final step
TIME_EVAL = "time/eval_seconds"
TIME_TOTAL = "time/total_seconds"

# -- tags ---------------------------------------------------------------------------------------
VARIANT = "variant"
DATASET = "dataset"
SEED = "seed"
FIDELITY = "fidelity"
DATASET_SOURCE = "dataset_source"  # where the dataset came from (a D4RL file, a generator, ...)
GIT_SHA = "git_sha"
RUN_KEY = "condt.run_key"  # a controller's unique key for a trial, shared by all its attempts
ERROR = "error"  # a failed trial's message
STOPPED_EARLY = "condt.stopped_early"  # why a search stopped the run (its status is KILLED)
RUNTIME_PREFIX = "runtime."  # `Trainer.runtime` facts, one tag each

# -- artifacts ----------------------------------------------------------------------------------
EMBEDDINGS_ARTIFACT = "embeddings.json"  # the Fig. 4 export
