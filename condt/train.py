"""The training loop (Alg. 2): optional L_SimRCRL pre-training of the embedding layers, then
L_DT + beta * L_SimRCRL (Eq. 5; beta = 0 is plain DT training).

Reads top to bottom: `Trainer.__init__` builds everything from one resolved RunConfig, `step()`
is one gradient step, `run()` is the loop with evaluation, probes, checkpoints and hooks. Metrics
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
from condt.config import RunConfig, TrainConfig, is_contrastive, uses_rotation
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
from condt.probes import RunProbes, StateProbe, pooled_frames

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
            "eval_return_mean": last.get("eval/return_mean"),
            "eval_normalized_mean": last.get("eval/normalized_mean"),
            "train_seconds": round(self.train_seconds, 3), "eval_seconds": round(self.eval_seconds, 3),
            "total_seconds": round(self.total_seconds, 3),
            "checkpoint": str(self.checkpoint) if self.checkpoint else None,
            **{k: v for k, v in self.last_metrics.items()},
        }

    def time_metrics(self) -> dict[str, float]:
        """The ``time/*`` metrics of the finished run (logged once, at its final step)."""
        return {names.TIME_TRAIN: self.train_seconds, names.TIME_EVAL: self.eval_seconds,
                names.TIME_TOTAL: self.total_seconds}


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
        self.cfg = cfg = config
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

        states = _StateSource(dataset, t.state_norm_eps)
        self.dt_sampler = DTBatchSampler(
            dataset, m.context_length, t.batch_size, t.rtg_scale, m.max_ep_len,
            sampling=t.trajectory_sampling, min_trajectory_length=t.min_trajectory_length,
            bucket_ids=self.bucket_ids if uses_rotation(cfg.variant) else None,
            state_eps=t.state_norm_eps, seed=seeds[0], states=states)
        self.con_sampler: ReturnBucketSampler | TrajectoryWindowSampler | None = None
        if self.contrastive:
            if c.classes == "return_bucket":
                self.con_sampler = ReturnBucketSampler(
                    dataset, self.bucket_ids, c.batch_size, t.rtg_scale, c.samples_per_class,
                    t.state_norm_eps, seed=seeds[1], states=states)
            else:
                self.con_sampler = TrajectoryWindowSampler(
                    dataset, c.window, c.batch_size, t.rtg_scale, c.samples_per_class,
                    c.include_padding, t.state_norm_eps, seed=seeds[1], states=states)
        self.states = states
        if device_samplers is None:
            device_samplers = self.device.type != "cpu"
        if device_samplers:  # the dataset on the device, its batches drawn there
            tables = DeviceTables(dataset, states, t.rtg_scale, m.max_ep_len, self.device,
                                  self.bucket_ids if uses_rotation(cfg.variant) else None)
            self.dt_sampler = on_device(self.dt_sampler, tables, _generator_seed(seeds[0]))
            if self.con_sampler is not None:
                self.con_sampler = on_device(self.con_sampler, tables, _generator_seed(seeds[1]))
        # the training forward: the model, or its torch.compile'd self (the same parameters)
        self.forward = torch.compile(self.model) if t.compile else self.model
        self.runtime = self._runtime_facts()

        self.optimizer = _adamw(
            [{"params": self.model.embedding_parameters()}, {"params": self.model.other_parameters()}],
            lr=t.lr, betas=tuple(t.betas), weight_decay=t.weight_decay)
        self.step_count = 0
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
        self.state_probe = StateProbe(
            self._probe_targets, self.step_tokens, dataset.num_transitions, size, seeds[4],
            num_actions=dataset.act_dim if dataset.discrete else None) if size >= 8 else None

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
        step = self.step_count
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
                out["loss/contrastive"] = l_con.detach()
                loss = l_con if pretrain else loss + beta * l_con
            if not pretrain:
                b = self.dt_sampler.sample()
                dev = self.device
                pred = self.forward(b.states.to(dev), b.actions.to(dev), b.returns_to_go.to(dev),
                                  b.timesteps.to(dev), mask=b.mask.to(dev),
                                  buckets=None if b.buckets is None else b.buckets.to(dev))
                l_dt = dt_loss(pred.float(), b.actions.to(dev), b.mask.to(dev), self.ds.discrete)
                out["loss/dt"] = l_dt.detach()
                loss = loss + l_dt
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
        self.optimizer.step()
        self.step_count += 1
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
        """Dataset steps `idx` as one-step windows through the input layers: each step's state
        and action token as the GPT sees them (positions added, embed_ln applied), (N, h) each."""
        was = self.model.training
        self.model.eval()
        k, parts = self.model.state_token_index, {"state": [], "action": []}
        m = self.cfg.model
        for lo in range(0, len(idx), chunk):
            i = idx[lo: lo + chunk]
            acts = torch.from_numpy(self.ds.actions[i])
            ts = torch.from_numpy(np.minimum(self.ds.timesteps[i], m.max_ep_len - 1))
            buckets = (torch.from_numpy(np.asarray(self.bucket_ids[i], dtype=np.int64))[:, None]
                       .to(self.device) if self.model.uses_rotation else None)
            x = self.model.input_tokens(
                self.states(i)[:, None].to(self.device),
                (acts.long() if self.ds.discrete else acts.float())[:, None].to(self.device),
                torch.from_numpy(self.ds.returns_to_go[i] / np.float32(self.cfg.train.rtg_scale))[:, None]
                .to(self.device), ts[:, None].to(self.device), buckets=buckets)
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

    def evaluate(self, progress: bool = False) -> EvalResult:
        e = self.cfg.eval
        return evaluate(self.model, self.spec, self.policy_inputs(), e.episodes, e.target_return, seed=e.seed,
                        batched=e.batched, deterministic=e.deterministic, max_steps=e.max_steps,
                        normalize=lambda r: normalized_score(self.cfg.dataset, r), device=self.device,
                        progress=progress)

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
        # the device and compilation are how the run trains, not what it is: a checkpoint resumes
        # on either
        how = {"device": True, "train": {"compile"}}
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
        self.step_count = int(state["step"])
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
    def _flush_metrics(self) -> dict[str, float]:
        out = {k: float(v) / self._accum_n[k] for k, v in self._accum.items()}
        self._accum.clear()
        self._accum_n.clear()
        return out

    def _progress_bar(self):
        from tqdm import tqdm

        return tqdm(total=self.total_steps, initial=self.step_count, desc=f"{self.cfg.variant}",
                    unit="step", dynamic_ncols=True)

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
            hooks.on_checkpoint(self.step_count, path)

    def run(self, hooks: TrainHooks | None = None, checkpoint_dir: Path | None = None,
            progress: bool = False) -> TrainResult:
        hooks = hooks or TrainHooks()
        t, e = self.cfg.train, self.cfg.eval
        sim_every = e.similarity_every if e.similarity_every else t.log_every
        eval_every = e.every or 0
        bar = self._progress_bar() if progress else None
        last_metrics: dict[str, float] = {}
        ckpt_path = (checkpoint_dir / "checkpoint.pt") if checkpoint_dir else None
        if hooks.on_start:
            hooks.on_start(dict(self.runtime))
        try:
            if self.step_count == 0 and hooks.on_metrics:
                hooks.on_metrics(0, {**self.similarity(), **self.state_information()})
            while self.step_count < self.total_steps:
                t0 = time.perf_counter()
                out = self.step()
                for k, v in out.items():
                    self._accum[k] = self._accum.get(k, 0.0) + v
                    self._accum_n[k] = self._accum_n.get(k, 0) + 1
                step = self.step_count
                main_step = step - t.pretrain_steps
                due = main_step > 0 and ((eval_every and main_step % eval_every == 0)
                                         or step == self.total_steps)
                # the state probe: at each evaluation and at the end of pre-training; its seconds
                # are evaluation time (state_information counts them), not training time
                t_probe = time.perf_counter()
                probe = (self.state_information() if due or (t.pretrain_steps and main_step == 0)
                         else {})
                t0 += time.perf_counter() - t_probe
                if step % t.log_every == 0 or step == self.total_steps:
                    metrics = self._flush_metrics()
                    metrics["lr"] = self.optimizer.param_groups[1]["lr"]
                    if step % sim_every == 0 or step == self.total_steps:
                        metrics.update(self.similarity())
                    metrics.update(probe)
                    last_metrics.update(metrics)
                    if bar is not None:
                        bar.set_postfix({k.split("/")[-1]: f"{v:.3g}" for k, v in metrics.items()
                                         if k.startswith("loss")})
                    self.train_seconds += time.perf_counter() - t0
                    t0 = time.perf_counter()
                    if hooks.on_metrics:
                        hooks.on_metrics(step, metrics)
                else:
                    self.train_seconds += time.perf_counter() - t0
                    if probe:
                        last_metrics.update(probe)
                        if hooks.on_metrics:
                            hooks.on_metrics(step, probe)
                if due and e.episodes > 0:
                    last_metrics.update(self._evaluate_at(step, hooks))
                if ckpt_path and t.checkpoint_every and step % t.checkpoint_every == 0:
                    self._checkpoint(ckpt_path, hooks)
                if bar is not None:
                    bar.update(1)
                if hooks.on_progress:
                    hooks.on_progress(step, self.total_steps)
                if hooks.should_stop and step % t.log_every == 0 and hooks.should_stop():
                    if ckpt_path:
                        self._checkpoint(ckpt_path, hooks)
                    raise TrainingCancelled(f"stopped at step {step}")
        finally:
            if bar is not None:
                bar.close()
        embeddings = self.embedding_export() if e.export_embeddings else None
        if ckpt_path:
            self._checkpoint(ckpt_path, hooks)
        return TrainResult(self.cfg, self.step_count, self.evals, self.train_seconds,
                           self.eval_seconds, self.total_seconds(), ckpt_path, embeddings,
                           last_metrics)
