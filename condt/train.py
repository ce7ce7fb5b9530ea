"""The training loop (Alg. 2): optional L_SimRCRL pre-training of the embedding layers, then
L_DT + beta * L_SimRCRL (Eq. 5; beta = 0 is plain DT training).

Reads top to bottom: `Trainer.__init__` builds everything from one resolved RunConfig, `step()`
is one gradient step, `run()` trains Alg. 2's two phases (`_pretraining_phase`, `_main_phase`),
each step followed by what is due at its end (`_advance`: the state probe, the metrics, the
evaluation, the checkpoint, progress, a requested stop). A trainer's config is fixed and its step
moves only by training or a loaded checkpoint (`jump_to` is for timing one phase). Metrics
leave through `TrainHooks` (MLflow, the Ray worker and the CLI's progress bar plug in there), so
the core imports no tracking, web or Ray code.

A checkpoint carries model, optimizer, step, torch and sampler RNG states and the pending log
accumulators: a resumed run continues bit-identically on CPU (tests/condt/test_train.py).

On a GPU the step keeps the device busy: the dataset lives in its memory and batches are drawn
there (`condt.data.device_samplers`), the step reads nothing back (the losses stay tensors,
summed on the device and read at each ``train.log_every``), ``train.precision: bf16`` runs it
under CUDA's bf16 autocast, and ``train.compile`` compiles the model's forward. The CPU keeps its
own path (numpy samplers, the fused kernels), unchanged.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from condt import mlflow_names as names
from condt.buckets import bucket_midpoints
from condt.config import EvalConfig, RunConfig, TrainConfig, is_contrastive, uses_rotation
from condt.data.catalog import get_spec, normalized_score
from condt.data.device_samplers import DeviceTables, on_device
from condt.data.samplers import (
    DTBatchSampler,
    ReturnBucketSampler,
    TrajectoryWindowSampler,
    _StateSource,
    dataset_buckets,
)
from condt.data.trajectories import OfflineDataset
from condt.devices import DeviceChoice, choose_device
from condt.evaluate import EvalResult, PolicyInputs, evaluate
from condt.losses import dt_loss, ntxent, rcrl, sim_rcrl
from condt.models import DecisionTransformer
from condt.probes import RunProbes
from condt.state_probe import StateProbe, pooled_frames

log = logging.getLogger("condt.train")


class TrainingCancelled(Exception):
    """Raised by `Trainer.run` when `hooks.should_stop()` says so (a checkpoint was written)."""


@dataclass
class TrainHooks:
    on_metrics: Callable[[int, dict[str, float]], None] | None = None
    on_eval: Callable[[int, EvalResult], None] | None = None
    on_checkpoint: Callable[[int, Path], None] | None = None
    on_progress: Callable[[int, int], None] | None = None
    should_stop: Callable[[], bool] | None = None
    on_start: Callable[[dict[str, Any]], None] | None = None  # told `Trainer.runtime` first


@dataclass
class TrainResult:
    config: RunConfig
    steps: int
    evals: list[dict[str, Any]] = field(default_factory=list)  # {"step", "returns", **summary}
    train_seconds: float = 0.0
    eval_seconds: float = 0.0
    total_seconds: float = 0.0
    checkpoint: Path | None = None
    embeddings: dict[str, Any] | None = None
    last_metrics: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        last = self.evals[-1] if self.evals else {}
        return {
            "variant": self.config.variant, "dataset": self.config.dataset, "seed": self.config.seed,
            "fidelity": self.config.fidelity, "steps": self.steps,
            "eval_return_mean": last.get(names.EVAL_RETURN),
            "eval_normalized_mean": last.get(names.EVAL_NORMALIZED),
            "train_seconds": round(self.train_seconds, 3), "eval_seconds": round(self.eval_seconds, 3),
            "total_seconds": round(self.total_seconds, 3),
            "checkpoint": str(self.checkpoint) if self.checkpoint else None,
            **{k: v for k, v in self.last_metrics.items()},
        }

    def time_metrics(self) -> dict[str, float]:
        """The ``time/*`` metrics of the finished run (logged once, at its final step)."""
        return {names.TIME_TRAIN: self.train_seconds, names.TIME_EVAL: self.eval_seconds,
                names.TIME_TOTAL: self.total_seconds}


@dataclass
class _Loop:
    """What one `Trainer.run` carries from step to step: its hooks, the checkpoint file, the
    progress bar and the latest value of each metric it reported (`TrainResult.last_metrics`)."""

    hooks: TrainHooks
    checkpoint: Path | None = None
    bar: Any = None  # a tqdm bar, with `progress`
    last_metrics: dict[str, float] = field(default_factory=dict)

    def report(self, step: int, metrics: dict[str, float]) -> None:
        self.last_metrics.update(metrics)
        if self.hooks.on_metrics:
            self.hooks.on_metrics(step, metrics)

    def show(self, metrics: dict[str, float]) -> None:
        """The losses of `metrics` beside the progress bar."""
        if self.bar is not None:
            self.bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in metrics.items()
                                  if k.startswith(names.LOSS_PREFIX)})

    def progressed(self, step: int, total: int) -> None:
        if self.bar is not None:
            self.bar.update(1)
        if self.hooks.on_progress:
            self.hooks.on_progress(step, total)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def learning_rates(tc: TrainConfig, step: int) -> tuple[float, float]:
    """(embedding-group lr, other-group lr) at global `step` (pre-training steps come first).

    paper: pre-training at Pre-Train lr, then linear warmup (+ optional cosine) to Main lr with
    the embedding layers slowed by `embedding_lr_scale` when they were pre-trained.
    reference: the code's LambdaLR reality (docs/fidelity.md item 8) - pre-training runs at pretrain_lr x
    factor(0) = pretrain_lr / W0 (W0 = pretrain_warmup_steps, the code's 10,000 in the reference
    preset, else warmup_steps); afterwards the embedding group warms up to pretrain_lr (its
    manual reset to lr lasts one step).
    """
    P, W = tc.pretrain_steps, tc.warmup_steps

    def warm(j: int) -> float:
        return min((j + 1) / W, 1.0) if W else 1.0

    if step < P:
        if tc.lr_schedule == "reference":
            return tc.pretrain_lr / (tc.pretrain_warmup_steps or W or 1), 0.0
        return tc.pretrain_lr, 0.0
    j = step - P
    f = warm(j)
    if tc.lr_decay == "cosine" and tc.steps > W:
        progress = max(0, j - W) / (tc.steps - W)
        f *= max(0.1, 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))
    if P and tc.lr_schedule == "reference":
        return (tc.lr if j == 0 else tc.pretrain_lr * f), tc.lr * f
    return tc.lr * (tc.embedding_lr_scale if P else 1.0) * f, tc.lr * f


def _adamw(groups: list[dict[str, Any]], **kw: Any) -> torch.optim.AdamW:
    """AdamW with the fused kernel where this torch has it (CPU since 2.4): the same update as
    the per-tensor loop, in one pass (measured 2.2 -> 0.6 ms per gym-config step here)."""
    try:
        return torch.optim.AdamW(groups, fused=True, **kw)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(groups, **kw)


def _cuda_rng_states() -> list[torch.Tensor] | None:
    """Every CUDA device's generator state where this process has CUDA (a checkpoint of a GPU
    run resumes with the same dropout masks there), else None."""
    return torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None


def _set_cuda_rng_states(states: list[torch.Tensor] | None) -> None:
    """Restore what `_cuda_rng_states` saved, for the devices this process has: a CPU run's
    checkpoint (None) leaves the CUDA generators as seeded, a GPU run's loads on a CPU-only
    machine, and a device the saving process had and this one lacks is skipped."""
    if not states or not torch.cuda.is_available():
        return
    for index, state in enumerate(states[:torch.cuda.device_count()]):
        torch.cuda.set_rng_state(state.cpu(), device=index)


def _generator_seed(seed: np.random.SeedSequence) -> int:
    """A torch generator's seed from a sampler's seed sequence."""
    return int(seed.generate_state(1, dtype=np.uint64)[0])


class Trainer:
    def __init__(self, config: RunConfig, dataset: OfflineDataset, device: DeviceChoice | None = None,
                 *, device_samplers: bool | None = None) -> None:
        """`config` must be resolved (`condt.experiment.resolve_config` or `prepare`). `device`:
        where to train and why (`condt.devices.choose_device`; by default chosen here from
        ``config.device``, in the trial's process). `device_samplers`: draw the batches on the
        device with torch (`condt.data.device_samplers`); default: off the CPU (True on the CPU
        runs that path there, for tests)."""
        self.spec = get_spec(config.dataset)
        self._cfg = cfg = config
        self._validate(cfg, dataset)
        self.ds = dataset
        self.device_choice = device or choose_device(cfg.device)
        self.device = torch.device(self.device_choice.device)
        if cfg.train.threads:
            torch.set_num_threads(cfg.train.threads)
        torch.manual_seed(cfg.seed)
        seeds = np.random.SeedSequence(cfg.seed).spawn(5)
        m, t, c = cfg.model, cfg.train, cfg.contrastive
        self.contrastive = is_contrastive(cfg.variant)

        # return buckets: DT+Rot's rotations and the paper's contrastive classes (one function)
        self.bucket_edges, self.bucket_ids = dataset_buckets(
            dataset, c.num_buckets, c.bucket_scheme, c.bucket_range, cfg.eval.target_return)
        rotation_loc, rotation_std = None, 1.0
        if uses_rotation(cfg.variant) and m.rotation == "shifted_gaussian":
            # the code's loc/std (docs/fidelity.md item 7): gym bucket midpoint / 1000, std 1;
            # Atari raw midpoint, std 10
            rotation_loc = bucket_midpoints(self.bucket_edges) / t.rtg_scale
            rotation_std = 10.0 if self.spec.domain == "atari" else 1.0
        self.model = DecisionTransformer(
            cfg.variant, m, dataset.state_shape, dataset.act_dim, dataset.discrete,
            num_buckets=c.num_buckets, seed=cfg.seed, rotation_loc=rotation_loc,
            rotation_std=rotation_std).to(self.device)
        if device_samplers is None:
            device_samplers = self.device.type != "cpu"
        self._make_samplers(seeds[0], seeds[1], device_samplers)
        # the training forward: the model, or its torch.compile'd self (the same parameters)
        self.forward = torch.compile(self.model) if t.compile else self.model
        self.runtime = self._runtime_facts()

        self.optimizer = _adamw(
            [{"params": self.model.embedding_parameters()}, {"params": self.model.other_parameters()}],
            lr=t.lr, betas=tuple(t.betas), weight_decay=t.weight_decay)
        self._step = 0
        self.total_steps = t.total_steps
        self._accum: dict[str, torch.Tensor] = {}
        self._accum_n: dict[str, int] = {}
        self.evals: list[dict[str, Any]] = []
        self.train_seconds = 0.0
        self.eval_seconds = 0.0
        self._prior_total = 0.0  # wall seconds of earlier sessions of this run (resumes)
        self._session_start = time.perf_counter()

        # the Fig. 3 probe set and the Fig. 4 export, over equal-width return buckets of the data
        self.probes = RunProbes(
            lambda n: dataset_buckets(dataset, n, "equal_width", "data")[1], self.latents,
            num_buckets=cfg.eval.similarity_probe_buckets, per_bucket=cfg.eval.similarity_probe_size,
            probe_seed=seeds[2], export_seed=seeds[3], tsne_seed=cfg.seed)
        # the state-information probe: how much of s (and a) the GPT's input tokens still carry
        size = cfg.eval.state_probe_size if dataset.frame_stack == 1 else min(cfg.eval.state_probe_size, 1000)
        conditions = self.model.uses_rotation or self.model.uses_product  # on the return bucket
        self.state_probe = StateProbe(
            self._probe_targets, self.step_tokens, dataset.episode_index, size, seeds[4],
            num_actions=dataset.act_dim if dataset.discrete else None,
            buckets=self.bucket_ids if conditions else None) if size >= 8 else None

    def _make_samplers(self, dt_seed: np.random.SeedSequence, con_seed: np.random.SeedSequence,
                       device_samplers: bool) -> None:
        """The DT batch sampler, the contrastive one (contrastive variants), their shared states;
        with `device_samplers`, the batches drawn on the device from the dataset there."""
        cfg, dataset = self.cfg, self.ds
        m, t, c = cfg.model, cfg.train, cfg.contrastive
        states = _StateSource(dataset, t.state_norm_eps)
        self.dt_sampler = DTBatchSampler(
            dataset, m.context_length, t.batch_size, t.rtg_scale, m.max_ep_len,
            sampling=t.trajectory_sampling, min_trajectory_length=t.min_trajectory_length,
            bucket_ids=self.bucket_ids if uses_rotation(cfg.variant) else None,
            state_eps=t.state_norm_eps, seed=dt_seed, states=states)
        self.con_sampler: ReturnBucketSampler | TrajectoryWindowSampler | None = None
        if self.contrastive:
            if c.classes == "return_bucket":
                self.con_sampler = ReturnBucketSampler(
                    dataset, self.bucket_ids, c.batch_size, t.rtg_scale, c.samples_per_class,
                    t.state_norm_eps, seed=con_seed, states=states)
            else:
                self.con_sampler = TrajectoryWindowSampler(
                    dataset, c.window, c.batch_size, t.rtg_scale, c.samples_per_class,
                    c.include_padding, t.state_norm_eps, seed=con_seed, states=states)
        self.states = states
        if device_samplers:  # the dataset on the device, its batches drawn there
            tables = DeviceTables(dataset, states, t.rtg_scale, m.max_ep_len, self.device,
                                  self.bucket_ids if uses_rotation(cfg.variant) else None)
            self.dt_sampler = on_device(self.dt_sampler, tables, _generator_seed(dt_seed))
            if self.con_sampler is not None:
                self.con_sampler = on_device(self.con_sampler, tables, _generator_seed(con_seed))

    @property
    def cfg(self) -> RunConfig:
        """The resolved config the trainer was built for (read-only: it sized the model, the
        samplers and the probes)."""
        return self._cfg

    @property
    def step_count(self) -> int:
        """Global steps trained so far, pre-training steps first (a loaded checkpoint's step)."""
        return self._step

    def jump_to(self, step: int) -> None:
        """Go on from global step `step` without training the steps before it: the learning rates,
        the phase and the contrastive cadence follow the step, the weights stay. For timing one
        phase's steps (`condt.throughput`, benchmarks/gpu.py), never within a run."""
        if not 0 <= step <= self.total_steps:
            raise ValueError(f"step {step} is outside this run's steps 0..{self.total_steps}")
        self._step = step

    def _runtime_facts(self) -> dict[str, Any]:
        """What this run really does where the config cannot say: the device it trains on ('auto'
        resolved), why (`condt.devices`), the GPUs it reserved and the GPU's name, whether the
        fused CPU kernels run (the same seed draws other dropout masks without them); on CPU,
        which linear kernel its precision runs on this CPU and the CPU itself
        (`condt.models.fast.capability`: linear_kernel, cpu, cpu_isa, bf16_native); and the
        contrastive batch size B_C the data allows (a return-bucket batch holds at most one class per eligible
        bucket: Pong's ~43 distinct returns give fewer than Table 5's 64)."""
        from condt.models import fast

        facts: dict[str, Any] = {**self.device_choice.facts(), "device": str(self.device)}
        facts["cpu_kernels"] = bool(self.cfg.model.dropout > 0
                                    and fast.uses_cpu_kernels(self.model.transformer, self.device))
        if self.device.type == "cuda":
            facts["gpu"] = torch.cuda.get_device_name(self.device)
        if self.device.type == "cpu":  # which linear this precision runs, on which CPU
            from condt.models.fast import capability

            facts.update(capability.probe().facts(self.cfg.train.precision,
                                                  self.model.transformer.cfg.fast))
        if self.con_sampler is not None:
            asked, got = self.cfg.contrastive.batch_size, self.con_sampler.B
            facts["contrastive_batch_size"] = got
            if got < asked:
                log.warning("%s: contrastive.batch_size %d cut to %d: only %d return buckets hold "
                            "%d steps each (B_C distinct buckets per batch, Alg. 2)", self.cfg.dataset,
                            asked, got, got, self.cfg.contrastive.samples_per_class)
        return facts

    @staticmethod
    def _validate(cfg: RunConfig, ds: OfflineDataset) -> None:
        missing = cfg.unresolved()
        if missing:
            raise ValueError(f"the config is not resolved ({', '.join(missing[:4])}"
                             f"{', ...' if len(missing) > 4 else ''} unset): pass it through "
                             "condt.experiment.resolve_config(config, dataset) first")
        spec = get_spec(cfg.dataset)
        if spec.discrete != ds.discrete:
            raise ValueError(f"dataset '{ds.name}' has {'discrete' if ds.discrete else 'continuous'} "
                             f"actions but '{cfg.dataset}' is a {spec.domain} dataset")
        if cfg.contrastive.loss == "sim_rcrl" and cfg.contrastive.samples_per_class < 2:
            raise ValueError("contrastive.loss='sim_rcrl' needs contrastive.samples_per_class >= 2")

    # -- one gradient step ---------------------------------------------------------------------
    def contrastive_loss(self, batch) -> torch.Tensor:
        C, m = batch.states.shape[:2]
        z = self.model.state_action_latent(
            batch.states.reshape(C * m, *batch.states.shape[2:]).to(self.device),
            batch.actions.reshape(C * m, *batch.actions.shape[2:]).to(self.device),
            batch.returns_to_go.reshape(C * m).to(self.device)).reshape(C, m, -1)
        # the loss itself in fp32, also under bf16 autocast: its logits are similarities / τ, which
        # bf16 would round to about 0.03 at 1/τ = 10 (docs/fidelity.md item 35)
        with torch.autocast(self.device.type, enabled=False):
            return self._contrastive_objective(z.float(), batch.labels)

    def _contrastive_objective(self, z: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        c = self.cfg.contrastive
        C, m = z.shape[:2]
        if c.loss == "sim_rcrl":  # anchor = first tuple of a class, positive = second (Eq. 4)
            return sim_rcrl(z[:, 0], z[:, 1], c.temperature, c.similarity, c.reduction)
        if c.loss == "ntxent":
            return ntxent(z.reshape(C * m, -1), labels.repeat_interleave(m).to(self.device),
                          c.temperature)
        # Eq. 2: negatives are the positives of the next class (a different bucket/window)
        return rcrl(self.model.discriminator, z[:, 0], z[:, 1], z.roll(1, dims=0)[:, 1])

    def step(self) -> dict[str, torch.Tensor]:
        t = self.cfg.train
        step = self._step
        pretrain = step < t.pretrain_steps
        lr_emb, lr_other = learning_rates(t, step)
        self.optimizer.param_groups[0]["lr"] = lr_emb
        self.optimizer.param_groups[1]["lr"] = lr_other
        beta = t.beta_after_pretrain if t.pretrain_steps else t.beta
        out: dict[str, torch.Tensor] = {}
        amp = torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=t.precision == "bf16")
        with amp:
            loss = torch.zeros((), device=self.device)
            if self.con_sampler is not None and (pretrain or (beta > 0 and step % t.contrastive_every == 0)):
                l_con = self.contrastive_loss(self.con_sampler.sample())
                out[names.LOSS_CONTRASTIVE] = l_con.detach()
                loss = l_con if pretrain else loss + beta * l_con
            if not pretrain:
                b = self.dt_sampler.sample()
                dev = self.device
                pred = self.forward(b.states.to(dev), b.actions.to(dev), b.returns_to_go.to(dev),
                                  b.timesteps.to(dev), mask=b.mask.to(dev),
                                  buckets=None if b.buckets is None else b.buckets.to(dev))
                l_dt = dt_loss(pred.float(), b.actions.to(dev), b.mask.to(dev), self.ds.discrete)
                out[names.LOSS_DT] = l_dt.detach()
                loss = loss + l_dt
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if pretrain and t.pretrain_freeze_return and self.model.embed_return is not None:
            for p in self.model.embed_return.parameters():  # AdamW skips a grad-less parameter
                p.grad = None
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
        self.optimizer.step()
        self._step += 1
        return out

    # -- probes and exports ----------------------------------------------------------------------
    @torch.no_grad()
    def latents(self, idx: np.ndarray) -> torch.Tensor:
        was = self.model.training
        self.model.eval()
        acts = torch.from_numpy(self.ds.actions[idx])
        z = self.model.state_action_latent(
            self.states(idx).to(self.device),
            (acts.long() if self.ds.discrete else acts.float()).to(self.device),
            torch.from_numpy(self.ds.returns_to_go[idx]
                             / np.float32(self.cfg.train.rtg_scale)).to(self.device))
        self.model.train(was)
        return z.float().cpu()

    def similarity(self) -> dict[str, float]:
        return self.probes.similarity()

    @torch.no_grad()
    def step_tokens(self, idx: np.ndarray, chunk: int = 1024) -> dict[str, torch.Tensor]:
        """Dataset steps `idx` as one-step windows through the input layers, (N, h) each: each
        step's state and action token as the GPT sees them (positions added, embed_ln applied),
        and its state token before them (``pre``: the embeddings' product or rotation only)."""
        was = self.model.training
        self.model.eval()
        k, parts = self.model.state_token_index, {"pre": [], "state": [], "action": []}
        m = self.cfg.model
        for lo in range(0, len(idx), chunk):
            i = idx[lo: lo + chunk]
            acts = torch.from_numpy(self.ds.actions[i])
            ts = torch.from_numpy(np.minimum(self.ds.timesteps[i], m.max_ep_len - 1))
            buckets = (torch.from_numpy(np.asarray(self.bucket_ids[i], dtype=np.int64))[:, None]
                       .to(self.device) if self.model.uses_rotation else None)
            rtg = torch.from_numpy(self.ds.returns_to_go[i] / np.float32(self.cfg.train.rtg_scale))
            inputs = (self.states(i)[:, None].to(self.device),
                      (acts.long() if self.ds.discrete else acts.float())[:, None].to(self.device),
                      rtg[:, None].to(self.device), ts[:, None].to(self.device))
            x = self.model.input_tokens(*inputs, buckets=buckets)
            parts["pre"].append(self.model.input_tokens(*inputs, buckets=buckets, before_positions=True)[:, k]
                                .float().cpu())
            parts["state"].append(x[:, k].float().cpu())
            parts["action"].append(x[:, k + 1].float().cpu())
        self.model.train(was)
        return {name: torch.cat(p) for name, p in parts.items()}

    def _probe_targets(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """What the state probe decodes: the normalised state (image states: pooled frames), the
        scaled return-to-go and the action."""
        s = self.states(idx).numpy()
        return {"state": pooled_frames(s) if s.dtype == np.uint8 else s.reshape(len(idx), -1),
                "return": self.ds.returns_to_go[idx] / np.float32(self.cfg.train.rtg_scale),
                "action": np.asarray(self.ds.actions[idx])}

    def state_information(self) -> dict[str, float]:
        """The ``probe/*`` metrics now (empty when the probe is off); its seconds count as
        evaluation time."""
        if self.state_probe is None:
            return {}
        t0 = time.perf_counter()
        out = self.state_probe.measure()
        self.eval_seconds += time.perf_counter() - t0
        return out

    def embedding_export(self) -> dict[str, Any]:
        return {"variant": self.cfg.variant, **self.probes.export()}

    def policy_inputs(self) -> PolicyInputs:
        """How the evaluation turns raw observations and returns into this model's inputs."""
        m, t = self.cfg.model, self.cfg.train
        return PolicyInputs(self.ds.state_mean, self.ds.state_std, t.state_norm_eps, t.rtg_scale,
                            m.context_length, m.max_ep_len, frames=self.ds.frame_stack > 1,
                            bucket_edges=self.bucket_edges if uses_rotation(self.cfg.variant) else None)

    def evaluate(self, progress: bool = False, **settings: Any) -> EvalResult:
        """Evaluate the policy now with the run's ``eval`` settings, or with `settings` (fields of
        `EvalConfig`: ``batched=False``, ``episodes=1``) in their place for this evaluation only."""
        e = self.cfg.eval
        if settings:
            e = EvalConfig.model_validate({**e.model_dump(), **settings})
        return evaluate(self.model, self.spec, self.policy_inputs(), e.episodes, e.target_return, seed=e.seed,
                        batched=e.batched, deterministic=e.deterministic, max_steps=e.max_steps,
                        normalize=lambda r: normalized_score(self.cfg.dataset, r), device=self.device,
                        progress=progress, lanes=e.lanes)

    # -- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        samplers = {name: sampler.rng_state() for name, sampler in self._samplers()}
        return {
            "format": 1, "config": self.cfg.model_dump(mode="json"), "step": self.step_count,
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(), "cuda_rng": _cuda_rng_states(), "samplers": samplers,
            "accum": {k: v.clone() for k, v in self._accum.items()}, "accum_n": dict(self._accum_n),
            "evals": self.evals, "train_seconds": self.train_seconds, "eval_seconds": self.eval_seconds,
            "total_seconds": self.total_seconds(),
        }

    def _samplers(self) -> list[tuple[str, Any]]:
        return [("dt", self.dt_sampler)] + ([("contrastive", self.con_sampler)]
                                            if self.con_sampler is not None else [])

    def total_seconds(self) -> float:
        return self._prior_total + time.perf_counter() - self._session_start

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != 1:
            raise ValueError("not a ConDT Lab checkpoint (unknown format)")
        saved = RunConfig.model_validate(state["config"])
        # the device, compilation and evaluation lanes are how the run trains and evaluates, not
        # what it is: a checkpoint resumes on either
        how = {"device": True, "train": {"compile"}, "eval": {"lanes"}}
        if saved.model_dump(exclude=how) != self.cfg.model_dump(exclude=how):
            raise ValueError("checkpoint was written by a different run config; resume with the "
                             "config stored in the checkpoint")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"].cpu())
        _set_cuda_rng_states(state.get("cuda_rng"))
        for name, sampler in self._samplers():
            if not sampler.set_rng_state(state["samplers"][name]):
                log.warning("the checkpoint's %s batches were drawn by the other kind of sampler "
                            "(numpy's on the CPU, torch's on a GPU: it was written on another kind "
                            "of device than %s): from here on the batches differ from an "
                            "uninterrupted run's", name, self.device)
        self._step = int(state["step"])
        self._accum, self._accum_n = dict(state["accum"]), dict(state["accum_n"])
        self.evals = list(state["evals"])
        self.train_seconds, self.eval_seconds = state["train_seconds"], state["eval_seconds"]
        self._prior_total = state["total_seconds"]
        self._session_start = time.perf_counter()

    def save_checkpoint(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)  # atomic: a crash never leaves a half-written checkpoint
        return path

    def load_checkpoint(self, path: Path) -> None:
        self.load_state_dict(torch.load(path, map_location=self.device, weights_only=False))

    # -- the loop --------------------------------------------------------------------------------
    def run(self, hooks: TrainHooks | None = None, checkpoint_dir: Path | None = None,
            progress: bool = False) -> TrainResult:
        """Train from the current step to the last (Alg. 2): the pre-training phase, then the main
        phase, each step followed by what is due at its end (`_advance`). `checkpoint_dir` gets
        ``checkpoint.pt`` every ``train.checkpoint_every`` steps, on a requested stop and at the
        end; `progress` shows a progress bar. Raises `TrainingCancelled` when `hooks.should_stop`
        says so."""
        loop = _Loop(hooks or TrainHooks(), (checkpoint_dir / "checkpoint.pt") if checkpoint_dir else None,
                     self._progress_bar() if progress else None)
        try:
            self._start(loop)
            self._pretraining_phase(loop)
            self._main_phase(loop)
        finally:
            loop.close()
        return self._finish(loop)

    def _start(self, loop: _Loop) -> None:
        """The runtime facts to the hooks and, before the first step, the untrained model's probes."""
        if loop.hooks.on_start:
            loop.hooks.on_start(dict(self.runtime))
        if self._step == 0 and loop.hooks.on_metrics:
            loop.hooks.on_metrics(0, {**self.similarity(), **self.state_information()})

    def _pretraining_phase(self, loop: _Loop) -> None:
        """Alg. 2's first loop: ``train.pretrain_steps`` steps of the contrastive loss alone (none
        left when resumed past them); the state probe measures the last one's model."""
        end = self.cfg.train.pretrain_steps
        while self._step < end:
            self._advance(loop, probe=self._step + 1 == end)

    def _main_phase(self, loop: _Loop) -> None:
        """Alg. 2's second loop: L_DT (+ beta x the contrastive loss) to the run's last step, with
        the state probe and an evaluation every ``eval.every`` main steps and at the last."""
        while self._step < self.total_steps:
            due = self._evaluation_due(self._step + 1)
            self._advance(loop, probe=due, evaluate=due)

    def _evaluation_due(self, step: int) -> bool:
        """Whether main-phase step `step` (global) ends with an evaluation."""
        every = self.cfg.eval.every or 0
        return bool(every and (step - self.cfg.train.pretrain_steps) % every == 0) or step == self.total_steps

    def _advance(self, loop: _Loop, *, probe: bool, evaluate: bool = False) -> None:
        """One training step, then what is due at its end, in this order: the state probe
        (`probe`: its seconds are evaluation time, not training time), the metrics (`_log`), the
        evaluation (`evaluate`, where the run has episodes), the periodic checkpoint, progress,
        and the stop the hooks may ask for."""
        started = time.perf_counter()
        self._accumulate(self.step())
        probe_started = time.perf_counter()
        measured = self.state_information() if probe else {}
        started += time.perf_counter() - probe_started
        step = self._step
        self._log(loop, step, measured, started)
        if evaluate and self.cfg.eval.episodes > 0:
            loop.last_metrics.update(self._evaluate_at(step, loop.hooks))
        every = self.cfg.train.checkpoint_every
        if loop.checkpoint and every and step % every == 0:
            self._checkpoint(loop.checkpoint, loop.hooks)
        loop.progressed(step, self.total_steps)
        self._stop_if_asked(loop, step)

    def _accumulate(self, losses: dict[str, torch.Tensor]) -> None:
        """Add a step's losses to the sums the next logged step averages (`_flush_metrics`)."""
        for k, v in losses.items():
            self._accum[k] = self._accum.get(k, 0.0) + v
            self._accum_n[k] = self._accum_n.get(k, 0) + 1

    def _flush_metrics(self) -> dict[str, float]:
        out = {k: float(v) / self._accum_n[k] for k, v in self._accum.items()}
        self._accum.clear()
        self._accum_n.clear()
        return out

    def _log(self, loop: _Loop, step: int, probe: dict[str, float], started: float) -> None:
        """The step's metrics to the hooks. At every ``train.log_every`` step and the last: the
        losses' means since the last such step, the learning rate, the similarity probe (every
        ``eval.similarity_every`` steps, default log_every, and at the last) and `probe`; at other
        steps `probe` alone, where it was measured. Training time runs from `started` to here."""
        t, last = self.cfg.train, step == self.total_steps
        metrics = probe
        if step % t.log_every == 0 or last:
            metrics = self._flush_metrics()
            metrics[names.LR] = self.optimizer.param_groups[1]["lr"]
            if step % (self.cfg.eval.similarity_every or t.log_every) == 0 or last:
                metrics.update(self.similarity())
            metrics.update(probe)
            loop.show(metrics)
        self.train_seconds += time.perf_counter() - started
        if metrics:
            loop.report(step, metrics)

    def _evaluate_at(self, step: int, hooks: TrainHooks) -> dict[str, float]:
        """Evaluate now (timed as evaluation), keep the record, tell the hooks; its summary."""
        t1 = time.perf_counter()
        res = self.evaluate()
        self.eval_seconds += time.perf_counter() - t1
        self.evals.append({"step": step, "returns": res.returns.tolist(), **res.summary()})
        if hooks.on_eval:
            hooks.on_eval(step, res)
        return res.summary()

    def _checkpoint(self, path: Path, hooks: TrainHooks) -> None:
        self.save_checkpoint(path)
        if hooks.on_checkpoint:
            hooks.on_checkpoint(self._step, path)

    def _stop_if_asked(self, loop: _Loop, step: int) -> None:
        """At a ``train.log_every`` step, ask `hooks.should_stop`; on yes, write the checkpoint and
        raise `TrainingCancelled`."""
        should_stop = loop.hooks.should_stop
        if should_stop and step % self.cfg.train.log_every == 0 and should_stop():
            if loop.checkpoint:
                self._checkpoint(loop.checkpoint, loop.hooks)
            raise TrainingCancelled(f"stopped at step {step}")

    def _finish(self, loop: _Loop) -> TrainResult:
        """After the last step: the embedding export (where asked for), the final checkpoint, the
        result."""
        embeddings = self.embedding_export() if self.cfg.eval.export_embeddings else None
        if loop.checkpoint:
            self._checkpoint(loop.checkpoint, loop.hooks)
        return TrainResult(self.cfg, self._step, self.evals, self.train_seconds, self.eval_seconds,
                           self.total_seconds(), loop.checkpoint, embeddings, loop.last_metrics)

    def _progress_bar(self):
        from tqdm import tqdm

        return tqdm(total=self.total_steps, initial=self._step, desc=f"{self.cfg.variant}",
                    unit="step", dynamic_ncols=True)
