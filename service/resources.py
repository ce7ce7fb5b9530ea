"""What each trial of a sweep reserves on Ray: GPUs (a fraction of one, to share it), CPUs and
memory; the sweep's ``resources`` block, and how a run's reservation follows from it.

Ray starts a trial's actor only where its reservation fits, so the reservation bounds how many
trials share a node: ``gpus_per_trial: 0.25`` puts four trials on each GPU. The default
reservations:

* GPUs: ``gpus_per_trial``, else the service's ``CONDT_GPUS_PER_RUN`` (default 1, a whole GPU),
  for ``device: 'cuda'`` (or ``'cuda:N'``; a whole GPU where ``CONDT_GPUS_PER_RUN`` is 0) and for
  ``'auto'`` (the service's default) on a cluster that has GPUs; none for ``'cpu'`` and for
  ``'auto'`` on a cluster without GPUs (its Ray totals when the run is submitted). The trial
  sees exactly the GPUs it reserved (none if none: `worker.ray_backend`) and ``'auto'`` trains
  on CUDA only where it reserved a GPU that torch sees (`condt.devices`; the run records which
  device and why).
* CPUs: ``train.threads``, else the service's ``CONDT_CPUS_PER_RUN``.
* Memory: none for gym and Adroit; ``ATARI_MEMORY_GB`` for Atari, whose frames dominate.

``gpus_per_trial > 0`` with ``device: 'cpu'`` is refused at submission: the GPU would be held and
never used. Set ``device`` to ``'auto'`` (or ``'cuda'``), or leave ``gpus_per_trial`` out. So is
``gpus_per_trial: 0`` with ``device: 'cuda'``: the trial would be shown no GPU.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from pydantic import BaseModel, ConfigDict, Field, field_validator

from condt.config import RunConfig, flatten
from condt.data.catalog import get_spec

GB = 1024**3
# An Atari trial's peak RSS: 2.1 GiB measured at the paper's Atari preset (Table 5: B = 128,
# K = 30) on generated Breakout sets of 3k and 20k transitions, where the data is a small share
# (benchmarks/atari_trial_memory.py, docs/performance.md), plus the in-memory dataset of the
# paper's 1 % DQN-replay, 500k transitions x 7101 B = 3.3 GiB (docs/datasets.md), plus the
# evaluation at the full horizon, 0.17 GiB: 5.6 GiB, rounded up
ATARI_MEMORY_GB = 6.0
# Ray counts fractional resources in units of 1/10,000
RAY_RESOURCE_PRECISION = 4


def ray_gpus(v: float, name: str = "gpus_per_trial") -> float:
    """`v` GPUs as Ray can reserve them (a fraction of one, or whole GPUs), else ValueError."""
    if v > 1 and v != int(v):
        raise ValueError(f"{name} {v:g}: above 1 it must be a whole number of GPUs (Ray "
                         "shares one GPU by fractions, not several), e.g. 1 or 2")
    if round(v, RAY_RESOURCE_PRECISION) != v:
        raise ValueError(f"{name} {v!r}: Ray counts GPUs in steps of 0.0001; round it, "
                         "e.g. 0.3333")
    return v


class Resources(BaseModel):
    """A sweep's ``resources`` block: what each of its trials reserves on Ray."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"gpus_per_trial": 0.25}, {"gpus_per_trial": 1, "cpus_per_trial": 4, "memory_gb": 8}]})

    gpus_per_trial: float | None = Field(
        None, ge=0, description="GPUs each trial reserves: a fraction of one to share a GPU (0.25: "
        "four trials per GPU), or a whole number; default CONDT_GPUS_PER_RUN (1) for device 'cuda' "
        "and for 'auto' on a cluster with GPUs, 0 otherwise")
    cpus_per_trial: int | None = Field(
        None, ge=1, description="CPUs each trial reserves (and its torch threads, unless "
        "train.threads is set); default train.threads, else CONDT_CPUS_PER_RUN")
    memory_gb: float | None = Field(
        None, gt=0, le=1_000_000, description="memory each trial reserves, in GiB; default "
        f"{ATARI_MEMORY_GB:g} for Atari datasets, none otherwise")

    @field_validator("gpus_per_trial")
    @classmethod
    def _ray_gpus(cls, v: float | None) -> float | None:
        return v if v is None else ray_gpus(v)

    def device_problem(self, config: dict[str, Any]) -> str | None:
        """Why these resources do not fit the sweep's config overrides (`config`), if they do
        not: GPUs reserved for runs that are told to train on the CPU, or none for runs told to
        train on CUDA."""
        device = flatten(config).get("device")
        if self.gpus_per_trial and device == "cpu":
            return (f"resources.gpus_per_trial is {self.gpus_per_trial:g} but config.device is 'cpu': "
                    "the GPU would be reserved and never used; set device to 'auto' or 'cuda', or "
                    "leave gpus_per_trial out")
        if self.gpus_per_trial == 0 and isinstance(device, str) and device.startswith("cuda"):
            return (f"resources.gpus_per_trial is 0 but config.device is {device!r}: the trial would "
                    "be shown no GPU; set gpus_per_trial above 0 (0.25 shares a GPU four ways), or "
                    "device to 'auto' or 'cpu'")
        return None


class Ask(NamedTuple):
    """One trial's reservation, as Ray's actor options take it."""

    num_cpus: int
    num_gpus: float
    memory: int | None  # bytes; None: none reserved


def trial_ask(config: RunConfig, cpus_per_run: int, resources: dict[str, Any] | None = None,
              cluster_gpus: float = 0.0, gpus_per_run: float = 1.0) -> Ask:
    """The reservation of a run with this (resolved) config under its sweep's `resources`
    (as stored: `Resources.model_dump()`, or None for the defaults) on a cluster with
    `cluster_gpus` GPUs in all (Ray's totals), the service's defaults `cpus_per_run` and
    `gpus_per_run` filling what the sweep leaves out."""
    res = Resources.model_validate(resources or {})
    cpus = res.cpus_per_trial or int(config.train.threads or cpus_per_run)
    gpus = res.gpus_per_trial
    if gpus is None:  # a run that names CUDA always holds some GPU
        gpus = (gpus_per_run or 1) if config.device.startswith("cuda") else gpus_per_run
    if config.device == "cpu" or (config.device == "auto" and cluster_gpus <= 0):
        gpus = 0
    memory_gb = res.memory_gb
    if memory_gb is None and get_spec(config.dataset).domain == "atari":
        memory_gb = ATARI_MEMORY_GB
    return Ask(cpus, float(gpus), None if memory_gb is None else int(memory_gb * GB))


def ask_problem(ask: Ask, cluster: dict[str, float]) -> str | None:
    """Why the run can never start on this cluster (Ray's totals, `ray.cluster_resources()`),
    if it asks for more than the whole cluster has; None while the totals are not known."""
    if not cluster:
        return None
    have_cpu, have_gpu = cluster.get("CPU", 0.0), cluster.get("GPU", 0.0)
    have_memory = cluster.get("memory")
    short = ask.num_cpus > have_cpu or ask.num_gpus > have_gpu
    if ask.memory is not None and have_memory is not None and ask.memory > have_memory:
        short = True
    if not short:
        return None
    memory = f" and {ask.memory / GB:.3g} GiB" if ask.memory is not None else ""
    has_memory = f" and {have_memory / GB:.3g} GiB" if ask.memory is not None and have_memory else ""
    return (f"waiting for resources: the run needs {ask.num_cpus} CPU and {ask.num_gpus:g} GPU{memory} "
            f"but the Ray cluster has {have_cpu:g} CPU and {have_gpu:g} GPU{has_memory} in all; add "
            "nodes, or lower the sweep's resources (gpus_per_trial, cpus_per_trial, memory_gb) / "
            "train.threads / use device 'cpu'")
