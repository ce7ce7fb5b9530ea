"""What this CPU runs of the fast path: probed once per process, at first use, and cached.

`probe()` reads the CPU's model name and feature flags (``/proc/cpuinfo``; `platform` elsewhere)
and runs the fused oneDNN linear (`torch.ops.mkldnn._linear_pointwise`) once on a tiny tensor
per dtype, inside try/except: oneDNN has no bf16 inner product below AVX-512 on x86 (an AVX2-only
CPU such as an AMD EPYC before Zen 4 raises "could not create a primitive descriptor for the
inner product forward propagation primitive"). The hot loop then only looks the answer up
(`fused_linear(dtype)`); it never catches that error.

Which CPU runs which kernel (docs/performance.md, "Which CPU runs which kernel"):

    CPU (cpu_isa)                    fp32 linear      bf16 linear       C++ kernels
    x86 AVX-512 + AMX (avx512_amx)   oneDNN fused     oneDNN fused      -march=native, 512-bit
    x86 AVX-512 (avx512[_bf16])      oneDNN fused     oneDNN fused      -march=native, 512-bit
    x86 AVX2 only (avx2)             oneDNN fused     fp32 GEMMs        -march=native
    aarch64                          as probed        as probed         -mcpu=native

Where the bf16 fused linear does not run, one line on stderr, once per process, says so. Without
native bf16 (an AVX2-only x86 CPU) bf16 then takes its products as fp32 GEMMs on the
bf16-rounded operands, each result rounded to bf16 (`linear._Fp32ComputedLinear`; the run's
`linear_kernel` is `fp32_compute`), and so does its attention; with native bf16, or with
`FAST_BF16_LINEAR` off, it takes the plain path, `F.linear` on bf16 operands, then ReLU:
what autocast's own linear computes. Everything else of the fast path (attention, the residual
joints, the C++ kernels) runs on every CPU in both dtypes.

`cpu_isa` is the widest class of the CPU's flags that oneDNN may use: ``ONEDNN_MAX_CPU_ISA``
(oneDNN's own cap, e.g. ``AVX2``) lowers it, and then also ``bf16_native``; that variable makes
this machine behave, for oneDNN, like the smaller CPU.

The fp32 linear's input gradient, g·W, is a GEMM of its own in the backward. ATen takes it from
MKL, whose sgemm runs its AVX2 code on AMD CPUs even where they have AVX-512 (Zen 4: 5.3 ms
against oneDNN's 2.9 ms for 3776 x 384 -> 128, 2 threads); on Intel's Xeon MKL was the faster.
So on an AMD x86 CPU with AVX-512 the fused linear takes g·W from oneDNN's linear, with W
transposed (`onednn_input_grad`, MLflow tag `runtime.input_grad_kernel`). On an AVX2-only AMD
CPU (Zen 3) both libraries run AVX2 code and MKL's was the faster (the whole fp32 step 0.977x
with oneDNN's), so it keeps ATen's matmul, as under ``ONEDNN_MAX_CPU_ISA=AVX2``.

The weight gradient, gᵀ·x (and the bias's), is the backward's other GEMM. On the same AMD CPUs
it comes from oneDNN's backward-weights primitive (`aten::mkldnn_linear_backward_weights`, which
takes MKLDNN-layout tensors: g and x are converted in each call), where MKL's sgemm would again
run AVX2 code (`onednn_weight_grad`, MLflow tag `runtime.weight_grad_kernel`; Zen 5: the whole
fp32 DT step 1.04-1.08x in the median pair, benchmarks/input_grad_kernel.py). The probe runs the
primitive once on a tiny tensor and keeps ATen's matmul where it fails or disagrees.

Overrides, for tests and benchmarks that compare the paths (benchmarks/bf16_without_native.py,
benchmarks/input_grad_kernel.py, `figures.py --bf16-linear / --input-grad`), not settings:
`FAST_BF16_LINEAR = False` forces the plain bf16 path (PyTorch's own bf16 `F.linear`) on any CPU
(True, the default, leaves it to the probe); `ONEDNN_INPUT_GRAD = True` / `False` takes g·W from
oneDNN / from ATen's matmul on any CPU (None, the default: the probe's choice), and
`ONEDNN_WEIGHT_GRAD` the same for gᵀ·x. They are read at
the first probe; `reset()` forgets the cached probe (and the notice), so whatever changes one
in-process calls it.
"""

from __future__ import annotations

import functools
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path

import torch

from condt.settings import get_settings

# the overrides (module docstring): read at the first probe, so `reset()` after a change
FAST_BF16_LINEAR = True
ONEDNN_INPUT_GRAD: bool | None = None
ONEDNN_WEIGHT_GRAD: bool | None = None
BF16_LINEAR_OFF = "the fused bf16 linear is switched off (capability.FAST_BF16_LINEAR)"

# x86 ISA classes, narrowest first; `cpu_isa` is one of these, or "aarch64" / the machine name
_X86_CLASSES = ("x86_64", "avx2", "avx512", "avx512_bf16", "avx512_amx")
_AVX512_CLASSES = ("avx512", "avx512_bf16", "avx512_amx")
# oneDNN's ONEDNN_MAX_CPU_ISA values -> the widest class they allow (prefix match, longest first)
_ONEDNN_CAPS = (("AVX512_CORE_AMX", "avx512_amx"), ("AVX10_1_512_AMX", "avx512_amx"),
                ("AVX512_CORE_FP16", "avx512_bf16"), ("AVX10_1_512", "avx512_bf16"),
                ("AVX512_CORE_BF16", "avx512_bf16"), ("AVX512_CORE", "avx512"), ("AVX2", "avx2"),
                ("AVX", "x86_64"), ("SSE41", "x86_64"), ("DEFAULT", "avx512_amx"), ("ALL", "avx512_amx"))
_FLAGS_SHOWN = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile", "bf16", "sve", "asimd")


@dataclass(frozen=True)
class CpuCapability:
    """One CPU as the fast path sees it (`probe()`)."""

    model: str                      # "Intel(R) Xeon(R) Platinum 8480+", "AMD EPYC 7763 ..."
    machine: str                    # platform.machine(): "x86_64", "aarch64"
    flags: frozenset[str] = field(repr=False)  # the feature flags (cpuinfo "flags" / "Features")
    isa: str                        # "avx512_amx" | "avx512_bf16" | "avx512" | "avx2" | "aarch64" ...
    bf16_native: bool               # bf16 instructions oneDNN may use (AVX512_BF16, AMX, Arm BF16)
    onednn_cap: str | None          # ONEDNN_MAX_CPU_ISA where set
    fused_linear: dict[str, bool] = field(default_factory=dict)  # "float32"/"bfloat16"/"float16"
    why_not: dict[str, str] = field(default_factory=dict)        # dtype -> why it does not run
    onednn_input_grad: bool = False  # the fp32 linear's g·W from oneDNN (AMD), not ATen's MKL matmul
    # bf16 linears and attention as fp32 GEMMs on bf16-rounded operands (`linear._Fp32ComputedLinear`):
    # no native bf16, no fused bf16 kernel, the fused fp32 one, and FAST_BF16_LINEAR on
    computes_bf16_in_fp32: bool = False
    # which generation of the model name: x86's "family 26 model 2" (an AMD EPYC says only
    # "AMD EPYC" in a virtual machine, Zen 3, 4 and 5 alike), Arm's implementer and part
    generation: str = ""
    onednn_weight_grad: bool = False  # the fp32 linear's gᵀ·x from oneDNN's backward-weights (AMD)

    @property
    def isa_flags(self) -> list[str]:
        return [f for f in _FLAGS_SHOWN if f in self.flags]

    def describe(self) -> str:
        """One line for benchmark headers and logs."""
        cap = f" (oneDNN capped at {self.onednn_cap})" if self.onednn_cap else ""
        def how(dtype: str, ok: bool) -> str:
            if ok:
                return "fused"
            return "on fp32 GEMMs" if dtype == "bfloat16" and self.computes_bf16_in_fp32 else "plain"
        linear = ", ".join(f"{d} {how(d, ok)}" for d, ok in self.fused_linear.items())
        gen = f" ({self.generation})" if self.generation else ""
        return (f"CPU {self.model}{gen}; ISA {self.isa}{cap}; flags {' '.join(self.isa_flags) or '-'}; "
                f"native bf16 {'yes' if self.bf16_native else 'no'}, AMX "
                f"{'yes' if 'amx_bf16' in self.flags and self.isa == 'avx512_amx' else 'no'}; "
                f"oneDNN linear: {linear or 'unavailable'}; fp32 input gradient "
                f"{'oneDNN' if self.onednn_input_grad else 'ATen matmul'}, weight gradient "
                f"{'oneDNN' if self.onednn_weight_grad else 'ATen matmul'}")

    def facts(self, precision: str, fast: bool = True) -> dict[str, object]:
        """`Trainer.runtime`'s CPU facts for a run in `precision` ("fp32" | "bf16"), with the
        fast path on (`GPTConfig.fast`) or off (then every linear is the plain one)."""
        dtype = "bfloat16" if precision == "bf16" else "float32"
        kernel = "plain"
        if fast and self.fused_linear.get(dtype):
            kernel = "onednn_fused"
        elif fast and self.computes_bf16_in_fp32 and dtype == "bfloat16":
            kernel = "fp32_compute"
        out: dict[str, object] = {
            "linear_kernel": kernel,
            "cpu": self.model, "cpu_isa": self.isa, "bf16_native": self.bf16_native}
        if self.generation:
            out["cpu_generation"] = self.generation
        if out["linear_kernel"] == "onednn_fused" and dtype == "float32":
            out["input_grad_kernel"] = "onednn" if self.onednn_input_grad else "aten_mm"
            out["weight_grad_kernel"] = "onednn" if self.onednn_weight_grad else "aten_mm"
        if self.onednn_cap:
            out["onednn_max_cpu_isa"] = self.onednn_cap
        return out


def _cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = "", frozenset()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if not model and key in ("model name", "Model", "cpu model", "Processor"):
                model = value.strip()
            elif not flags and key in ("flags", "Features"):
                flags = frozenset(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine() or "unknown CPU", flags


def _generation(text: str | None = None) -> str:
    """The CPU's generation from /proc/cpuinfo (`text`, else the file): x86's "family F model M",
    Arm's "implementer 0xI part 0xP"; "" where it says neither."""
    if text is None:
        try:
            text = Path("/proc/cpuinfo").read_text()
        except OSError:
            return ""
    seen: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("cpu family", "model", "CPU implementer", "CPU part") and key not in seen:
            seen[key] = value.strip()
        if not line.strip() and seen:  # the first processor's block is enough
            break
    if "cpu family" in seen and "model" in seen:
        return f"family {seen['cpu family']} model {seen['model']}"
    if "CPU implementer" in seen and "CPU part" in seen:
        return f"implementer {seen['CPU implementer']} part {seen['CPU part']}"
    return ""


def _isa_class(machine: str, flags: frozenset[str]) -> str:
    if machine in ("x86_64", "amd64", "i386", "i686"):
        if "avx512f" in flags:
            if "amx_bf16" in flags:
                return "avx512_amx"
            return "avx512_bf16" if "avx512_bf16" in flags else "avx512"
        return "avx2" if "avx2" in flags else "x86_64"
    if machine in ("aarch64", "arm64"):
        return "aarch64"
    return machine or "unknown"


def _capped(isa: str, cap: str | None) -> str:
    if not cap or isa not in _X86_CLASSES:
        return isa
    allowed = next((c for prefix, c in _ONEDNN_CAPS if cap.upper().startswith(prefix)), None)
    if allowed is None:
        return isa
    return _X86_CLASSES[min(_X86_CLASSES.index(isa), _X86_CLASSES.index(allowed))]


def _try_linear(dtype: torch.dtype) -> str | None:
    """None where the fused oneDNN linear runs in `dtype` (forward, bias + ReLU), else why not."""
    if not torch.backends.mkldnn.is_available():
        return "this torch has no oneDNN"
    op = getattr(torch.ops.mkldnn, "_linear_pointwise", None)
    if op is None:
        return "this torch has no mkldnn._linear_pointwise"
    # its own generator: probing on a run's first step must not move the seeded default one
    gen = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(*shape, generator=gen).to(dtype) for shape in ((3, 8), (4, 8), (4,)))
    try:
        y = op(x, w, b, "relu", [], "")
    except RuntimeError as e:
        return f"oneDNN: {str(e).strip().splitlines()[0].split('. ')[0][:120]}"
    ref = torch.relu(x.float() @ w.float().t() + b.float())
    if not torch.allclose(y.float(), ref, atol=0.1, rtol=0.05):
        return "oneDNN's result differs from F.linear's"
    return None


def onednn_backward_weights(g: torch.Tensor, x: torch.Tensor, w: torch.Tensor,
                            bias: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(gᵀ·x, and g's column sums where `bias`) for g (N, out), x (N, in), w (out, in), fp32,
    from oneDNN's backward-weights primitive; it takes MKLDNN-layout tensors, so g and x are
    converted here (a copy each: the module docstring says where this is still the faster); `w`
    gives only the result's shape and dtype, and goes in dense (the same bits as converted). The
    fused linear's backward calls it where `CpuCapability.onednn_weight_grad` is on."""
    gw, gb = torch.ops.aten.mkldnn_linear_backward_weights(g.contiguous().to_mkldnn(),
                                                            x.contiguous().to_mkldnn(),
                                                            w.contiguous(), bias)
    dense = lambda t: t.to_dense() if t.is_mkldnn else t  # noqa: E731
    return dense(gw), dense(gb) if bias else None


def _try_weight_grad() -> bool:
    """Whether oneDNN's backward-weights primitive runs here and gives gᵀ·x and the bias's
    gradient (`onednn_backward_weights` on a tiny tensor)."""
    op = getattr(torch.ops.aten, "mkldnn_linear_backward_weights", None)
    if op is None or not torch.backends.mkldnn.is_available():
        return False
    gen = torch.Generator().manual_seed(0)
    g, x, w = (torch.randn(*shape, generator=gen) for shape in ((6, 4), (6, 8), (4, 8)))
    with torch.autocast("cpu", enabled=False):  # the probe may first run inside a bf16 step
        try:
            gw, gb = onednn_backward_weights(g, x, w, bias=True)
        except RuntimeError:
            return False
        return (torch.allclose(gw, g.t() @ x, atol=1e-4, rtol=1e-4) and gb is not None
                and torch.allclose(gb, g.sum(0), atol=1e-4, rtol=1e-4))


@functools.lru_cache(maxsize=1)
def probe() -> CpuCapability:
    """This CPU's capability (runs once; `reset()` forgets it)."""
    model, flags = _cpuinfo()
    machine = platform.machine().lower()
    cap = get_settings().onednn_max_cpu_isa
    hw = _isa_class(machine, flags)
    isa = _capped(hw, cap)
    if isa in _X86_CLASSES:
        native = isa in ("avx512_bf16", "avx512_amx")
    else:
        native = "bf16" in flags
    fused: dict[str, bool] = {}
    why: dict[str, str] = {}
    for dtype in (torch.float32, torch.bfloat16, torch.float16):
        name = str(dtype).removeprefix("torch.")
        reason = _try_linear(dtype)
        if dtype == torch.bfloat16 and reason is None and not FAST_BF16_LINEAR:
            reason = BF16_LINEAR_OFF
        fused[name] = reason is None
        if reason is not None:
            why[name] = reason
    input_grad = fused["float32"] and (ONEDNN_INPUT_GRAD if ONEDNN_INPUT_GRAD is not None else
                                       onednn_input_grad_by_default(isa, model))
    weight_grad = fused["float32"] and (ONEDNN_WEIGHT_GRAD if ONEDNN_WEIGHT_GRAD is not None else
                                        onednn_input_grad_by_default(isa, model)) and _try_weight_grad()
    in_fp32 = not native and not fused["bfloat16"] and fused["float32"] and FAST_BF16_LINEAR
    return CpuCapability(model, machine, flags, isa, native, cap, fused, why, input_grad, in_fp32,
                         _generation(), weight_grad)


def onednn_input_grad_by_default(isa: str, model: str) -> bool:
    """Whether the fp32 g·W comes from oneDNN without an override: on AMD CPUs with AVX-512,
    where MKL's sgemm would run its AVX2 code."""
    return isa in _AVX512_CLASSES and model.upper().startswith("AMD")


@functools.lru_cache(maxsize=None)
def fused_linear(dtype: torch.dtype) -> bool:
    """Whether `condt.models.fast.linear` runs oneDNN's fused kernel in `dtype` on this CPU.
    The first no for a low-precision dtype prints one line on stderr (once per process)."""
    cap = probe()
    name = str(dtype).removeprefix("torch.")
    ok = cap.fused_linear.get(name, False)
    short = {"bfloat16": "bf16", "float16": "fp16"}.get(name)
    if not ok and short is not None:
        capped = f", oneDNN capped at {cap.onednn_cap}" if cap.onednn_cap else ""
        what = (BF16_LINEAR_OFF if cap.why_not.get(name) == BF16_LINEAR_OFF
                else f"this CPU ({cap.model}, {cap.isa.upper()}{capped}) has no oneDNN {short} linear")
        if short == "bf16" and cap.computes_bf16_in_fp32:
            how = ("bf16 takes its products as fp32 GEMMs on bf16-rounded operands (no native bf16 "
                   "here: expect it slower than fp32)")
        else:
            slow = "" if cap.bf16_native else " (no native bf16 here: expect it slower than fp32)"
            how = f"{short} runs the plain F.linear path{slow}"
        print(f"condt: {what}: {how}", file=sys.stderr, flush=True)
    return ok


def reset() -> None:
    """Forget the probe and the notice (after a change of the overrides, or of the CPU's
    environment, in-process)."""
    probe.cache_clear()
    fused_linear.cache_clear()


def main() -> int:
    print(probe().describe())
    return 0

