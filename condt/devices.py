"""Which torch device a run trains on, and why: one decision, made in the trial's process.

A run's ``device`` is ``'cpu'``, ``'cuda'`` / ``'cuda:N'``, or ``'auto'``. Under a scheduler the
trial also knows how many GPUs it reserved (``gpus_reserved``: the Ray actor's share, 0.5 for
half a GPU); run by hand (``condt train``) it reserved nothing and knows nothing (None).

=============  ===============================  =========================================
device         GPUs reserved                    trains on
=============  ===============================  =========================================
cpu            any                              the CPU
cuda, cuda:N   any                              that GPU; no CUDA device here: an error
auto           None (by hand)                   CUDA where torch sees a device, else CPU
auto           0                                the CPU (the trial holds no GPU)
auto           > 0                              CUDA; torch sees no device: the CPU, said
                                                in the reason and a warning
=============  ===============================  =========================================

Why ``auto`` with a reserved GPU that torch cannot see falls back rather than fails: ``auto``
asks for the best this process has, and a node whose GPU is declared but unusable (a CPU build
of torch, a driver that does not answer, Ray's logical GPUs in the tests) still trains; the
recorded reason says the reserved GPU sat idle and what to fix. ``cuda`` asks for a GPU by name,
so there it is an error that says what is missing. `DeviceChoice.facts` is what the run records
(``runtime.device``, ``runtime.device_reason``, ``runtime.gpus_reserved``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from condt.settings import get_settings

log = logging.getLogger(__name__)


class DeviceUnavailable(ValueError):
    """A run asked for CUDA by name where this process has none."""


@dataclass(frozen=True)
class CudaFacts:
    """What torch says about CUDA in this process."""

    available: bool
    device_count: int
    torch_version: str
    built_with: str | None  # torch.version.cuda: None for a CPU-only build
    visible_devices: str | None  # CUDA_VISIBLE_DEVICES as this process has it (None: unset)

    @classmethod
    def probe(cls) -> CudaFacts:
        import torch

        available = torch.cuda.is_available()
        return cls(available, torch.cuda.device_count() if available else 0, torch.__version__,
                   torch.version.cuda, get_settings().cuda_visible_devices)

    def why_none(self) -> str:
        """Why torch sees no CUDA device, in words a user can act on."""
        if self.built_with is None:
            return f"this torch ({self.torch_version}) is a CPU-only build"
        if self.visible_devices is not None and not self.visible_devices.strip():
            return "CUDA_VISIBLE_DEVICES is empty in this process"
        return (f"no CUDA driver or device answered (torch {self.torch_version}, CUDA "
                f"{self.built_with}, CUDA_VISIBLE_DEVICES={self.visible_devices!r})")


@dataclass(frozen=True)
class DeviceChoice:
    """The device a run trains on and the reason, as the run records them."""

    device: str  # a torch device string: 'cpu', 'cuda', 'cuda:1'
    reason: str
    gpus_reserved: float | None = None

    def facts(self) -> dict[str, Any]:
        out: dict[str, Any] = {"device": self.device, "device_reason": self.reason}
        if self.gpus_reserved is not None:
            out["gpus_reserved"] = self.gpus_reserved
        return out


def choose_device(device: str, gpus_reserved: float | None = None,
                  cuda: CudaFacts | None = None) -> DeviceChoice:
    """The device `device` means in this process (the table in the module docstring). Under a
    scheduler (`gpus_reserved` given) the reason ends with the CUDA_VISIBLE_DEVICES the trial got.
    `cuda` defaults to what torch says here; tests pass other facts."""
    cuda = cuda if cuda is not None else CudaFacts.probe()
    name, reason = _choose(device, gpus_reserved, cuda)
    if gpus_reserved is not None:
        visible = "unset" if cuda.visible_devices is None else repr(cuda.visible_devices)
        reason += f" (CUDA_VISIBLE_DEVICES {visible})"
    return DeviceChoice(name, reason, gpus_reserved)


def _choose(device: str, gpus_reserved: float | None, cuda: CudaFacts) -> tuple[str, str]:
    held = "" if gpus_reserved is None else f"the trial reserved {gpus_reserved:g} GPU; "
    if device == "cpu":
        return "cpu", f"{held}device is 'cpu'"
    if device != "auto":  # cuda, cuda:N (RunConfig checked it is a torch device)
        if not cuda.available:
            raise DeviceUnavailable(
                f"device is {device!r} but torch sees no CUDA device: {cuda.why_none()}. Install a "
                "CUDA build of torch on this node, run where a GPU is reserved for the trial "
                "(resources.gpus_per_trial), or set device to 'auto' or 'cpu'")
        return device, f"{held}device is {device!r}"
    if gpus_reserved is None:
        if cuda.available:
            return "cuda", f"auto: torch sees {cuda.device_count} CUDA device(s)"
        return "cpu", f"auto: torch sees no CUDA device ({cuda.why_none()})"
    if gpus_reserved <= 0:
        return "cpu", ("auto: the trial reserved no GPU (the cluster has none, or "
                       "resources.gpus_per_trial is 0)")
    if cuda.available:
        return "cuda", f"auto: {held}torch sees it"
    reason = (f"auto: {held}torch sees no CUDA device ({cuda.why_none()}), so it trains on the CPU "
              "and the GPU stays idle; install a CUDA build of torch on the GPU nodes, or set "
              "resources.gpus_per_trial to 0")
    log.warning("%s", reason)
    return "cpu", reason
