"""The names a trial's MLflow run, and a sweep's parent run, are written with and read back by:
metrics, tags and artifacts.

In the spirit of MLflow's own ``mlflow.utils.mlflow_tags``: one module of constants, so the
writers (`condt.tracking`, the training loop, the evaluation, the probes, the service's sweep
parents) and the readers (the service's `mlflow_reader` and results, the dashboard) cannot drift
apart. No other module of the project writes one of these names as a literal:
tests/condt/test_mlflow_names.py reads their sources and fails on one.
Plain strings, no imports.
"""

from __future__ import annotations

# -- metrics ------------------------------------------------------------------------------------
LOSS_PREFIX = "loss/"  # the families: every metric below but `LR` is one of them
EVAL_PREFIX = "eval/"
SIMILARITY_PREFIX = "similarity/"
PROBE_PREFIX = "probe/"
TIME_PREFIX = "time/"
SYSTEM_PREFIX = "system/"  # MLflow's system metrics (`condt.system_metrics`), written by MLflow

LOSS_DT = "loss/dt"  # Eq. 1, the action loss
LOSS_CONTRASTIVE = "loss/contrastive"  # Eq. 2 / Eq. 4 / NT-Xent
LR = "lr"  # the learning rate of the non-embedding parameters, at each logged step
SIMILARITY_POSITIVE = "similarity/positive"  # Fig. 3
SIMILARITY_NEGATIVE = "similarity/negative"
EVAL_RETURN = "eval/return_mean"  # mean episode return of one evaluation
EVAL_RETURN_STD = "eval/return_std"
EVAL_NORMALIZED = "eval/normalized_mean"  # D4RL-normalised (x100)
EVAL_LENGTH = "eval/length_mean"  # mean episode length
PROBE_STATE_PREFIX = "probe/state_r2/"  # the state-information probe (docs/fidelity.md)


def probe_state(token: str, reader: str, stat: str = "") -> str:
    """The state probe's R² of one reader on one token (``probe/state_r2/pre_knn``), or its
    interval's bounds and null (`stat` ``lo``, ``hi``, ``null``: ``probe/state_r2/pre_knn_lo``)."""
    return f"{PROBE_STATE_PREFIX}{token}_{reader}" + (f"_{stat}" if stat else "")


PROBE_STATE_R2 = probe_state("post", "linear")  # the classic probe: the GPT's input, linearly
# what a run's summary and a results cell's flag read (`condt.state_probe.state_information_summary`):
# the GPT's input read linearly, and every reader of the pre-LayerNorm token (one that keeps the
# state shows it is there)
PROBE_SUMMARY_METRICS = tuple(probe_state(token, reader, stat) for token, reader in
                              (("post", "linear"), ("pre", "knn"), ("pre", "linear"), ("pre", "bucket"))
                              for stat in ("", "lo", "hi"))
PROBE_ACTION_R2 = "probe/action_r2"
PROBE_ACTION_ACC = "probe/action_acc"
PROBE_RETURN_R2 = "probe/return_r2"
TIME_TRAIN = "time/train_seconds"  # logged once, at the final step
TIME_EVAL = "time/eval_seconds"
TIME_TOTAL = "time/total_seconds"
# a trial's start: from its process's start (a Ray actor's: when Ray placed it) to its training
# loop; and before that, from its submission to the scheduler to its process's start (waiting for
# free resources). Logged once per attempt, at the step it starts from.
TIME_START = "time/start_seconds"
TIME_QUEUED = "time/queued_seconds"

# -- a trial's tags -----------------------------------------------------------------------------
VARIANT = "variant"
DATASET = "dataset"
SEED = "seed"
FIDELITY = "fidelity"
DATASET_SOURCE = "dataset_source"  # where the dataset came from (a D4RL file, a generator, ...)
GIT_SHA = "git_sha"
RUN_KEY = "condt.run_key"  # a controller's unique key for a trial, shared by all its attempts
SWEEP_ID = "condt.sweep_id"  # the controller's sweep and run a trial belongs to
SERVICE_RUN_ID = "condt.service_run_id"
CONFIG_INDEX = "condt.config_index"  # a search's configuration the trial trains
ERROR = "error"  # a failed trial's message
MODEL_ERROR = "condt.model_error"  # why the policy could not be logged as a model
STOPPED_EARLY = "condt.stopped_early"  # why a search stopped the run (its status is KILLED)
RUNTIME_PREFIX = "runtime."  # `Trainer.runtime` facts, one tag each


def runtime_tag(fact: str) -> str:
    """The tag of one `Trainer.runtime` fact (``runtime.device``, ...)."""
    return RUNTIME_PREFIX + fact


# -- a sweep's parent run's tags (`service.mlflow_parent`) ----------------------------------------
ROLE = "condt.role"
ROLE_SWEEP = "sweep"  # ROLE's value on a sweep's parent run
SWEEP_KEY = "condt.sweep_key"  # <controller instance>/<sweep id>
SWEEP_NAME = "condt.sweep_name"
SWEEP_ARTIFACTS = "condt.sweep_artifacts"  # SWEEP_ARTIFACTS_WRITTEN once the start's artifacts are
SWEEP_ARTIFACTS_WRITTEN = "written"
SWEEP_STATUS = "condt.sweep_status"  # the sweep's status when it ended
SEARCH_ALGORITHM = "condt.search_algorithm"

# -- MLflow's own tags, as `mlflow.utils.mlflow_tags` names them (tests/condt/test_mlflow_names.py
# pins them), and MLflow 3's experiment view ---------------------------------------------------
MLFLOW_RUN_NAME = "mlflow.runName"
MLFLOW_PARENT_RUN_ID = "mlflow.parentRunId"
MLFLOW_SOURCE_TYPE = "mlflow.source.type"
MLFLOW_GIT_COMMIT = "mlflow.source.git.commit"
MLFLOW_DATASET_CONTEXT = "mlflow.data.context"  # a dataset input's tag
EXPERIMENT_KIND = "mlflow.experimentKind"  # an experiment's tag: which view the UI opens

# -- artifacts ----------------------------------------------------------------------------------
RUN_CONFIG_ARTIFACT = "run_config.json"  # the resolved RunConfig
EVAL_RETURNS_ARTIFACT = "eval_returns.json"  # every evaluation's episode returns
EMBEDDINGS_ARTIFACT = "embeddings.json"  # the Fig. 4 export
SUMMARY_ARTIFACT = "summary.json"  # `TrainResult.summary`
CHECKPOINT_ARTIFACTS = "checkpoint"  # the folder of the final checkpoint
POLICY_MODEL = "policy"  # the logged model's name (``runs:/<run id>/policy``)
SWEEP_PAYLOAD_ARTIFACT = "sweep/payload.json"  # a parent run's: the sweep as its POST body
SWEEP_ESTIMATE_ARTIFACT = "sweep/estimate.json"  # the dry run's estimate
SWEEP_RESULTS_ARTIFACT = "results/sweep.json"  # the ended sweep and its runs, as the API shows them
SWEEP_RUNS_ARTIFACT = "results/runs.csv"  # one row per run
SEARCH_RESULTS_ARTIFACT = "results/search.json"  # a search's ranked configurations
