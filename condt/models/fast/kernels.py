"""The fused CPU kernels of `cpu_kernels.cpp`: built on first use, with a pure-PyTorch fallback.

`available()` compiles the C++ file once per machine with torch's JIT extension builder (g++ and
ninja, about 10 s; `make setup` does it ahead, via `main()`) and caches it in torch's extension
directory (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``). It is compiled for
the CPU it runs on (`cflags`: x86 ``-march=native``, with ``-mprefer-vector-width=512`` only
where the CPU has AVX-512; aarch64 ``-mcpu=native``; a generic ``-O3`` build where the compiler
refuses those), so the build's name carries a fingerprint of the CPU's feature flags (a home
directory shared by different machines gets one build per kind of CPU), a hash of the source
and the flags (two checkouts of different versions never load each other's build) and one of
the environment (two virtual environments never rebuild each other's).
If the build fails (no compiler, another platform), a warning says why once and every caller
keeps its plain PyTorch path; ``CONDT_CPU_KERNELS=0`` turns the kernels off outright.

What the kernels compute is described in the C++ file. The entry points the fast path uses are
`apply_mask` (attention's weights, forward and backward: `condt.models.fast.attention`),
`relu_grad_bias` (in `condt.models.fast.linear`'s backward) and `add_dropout_layer_norm` (an
autograd function: the GPT's residual joints, which hold every other dropout of the GPT:
`condt.models.fast.blocks`).
"""

from __future__ import annotations

import functools
import hashlib
import platform
import shutil
import sys
import warnings
from pathlib import Path

import torch

from condt.models.fast.dropout import effective_p
from condt.settings import get_settings, prepend_path

_SOURCE = Path(__file__).with_name("cpu_kernels.cpp")
_DTYPES = (torch.float32, torch.bfloat16)


def _cpu_fingerprint() -> str:
    """8 hex digits of the CPU's model and feature flags (what -march=native compiles for)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in info.splitlines() if ln.startswith(("flags", "model name", "Features"))]
        key = "\n".join(sorted(set(lines)))
    except OSError:
        key = platform.machine() + platform.processor()
    return hashlib.sha1(key.encode()).hexdigest()[:8]


def _environment_fingerprint() -> str:
    """6 hex digits of the interpreter and torch: two virtual environments (two checkouts) write
    different build files for the same source, and sharing one build directory would make each
    rebuild the other's build whenever they alternate."""
    return hashlib.sha1(f"{sys.prefix}|{torch.__version__}|{torch.__file__}".encode()).hexdigest()[:6]


# -O3 and the CPU's own instruction set: gcc vectorizes the plain loops for this CPU;
# reassociating float sums lets it vectorize the reductions too (their order is fixed at compile
# time, so runs repeat)
_COMMON = ["-O3", "-fopenmp", "-fno-math-errno", "-fassociative-math", "-fno-signed-zeros",
           "-fno-trapping-math"]


def cflags(machine: str, flags: frozenset[str] | set[str]) -> list[str]:
    """The compiler flags for this CPU (`machine` as platform.machine(), `flags` its cpuinfo
    flags): x86 -march=native, plus 512-bit vectors only where the CPU has AVX-512 (on an
    AVX2-only CPU gcc's default 256 bits are the widest); aarch64 -mcpu=native (gcc there does
    not always take -march=native); anything else a generic -O3 build."""
    machine = machine.lower()
    if machine in ("x86_64", "amd64", "i386", "i686"):
        return [*_COMMON, "-march=native", *(["-mprefer-vector-width=512"] if "avx512f" in flags else [])]
    if machine in ("aarch64", "arm64"):
        return [*_COMMON, "-mcpu=native"]
    return list(_COMMON)


def _cpu_flags() -> frozenset[str]:
    from condt.models.fast.capability import _cpuinfo

    return _cpuinfo()[1]


_CFLAGS = cflags(platform.machine(), _cpu_flags())


# A build takes ~10 s (a minute on a loaded machine). torch's builder holds a `lock` file in the
# build directory and every other process waits, forever, for it to go: a build that was killed
# leaves it behind (and perhaps an empty .so), and every later trial would hang in its start.
STALE_LOCK_S = 300.0


def clear_stale_build(build_dir: Path, name: str, stale_after_s: float = STALE_LOCK_S) -> None:
    """Wait for another process's build to finish; remove its lock once it is older than any
    build takes (that process is gone), and an empty .so such a build left."""
    import time

    lock = build_dir / "lock"
    while lock.exists():
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:  # the build finished meanwhile
            break
        if age > stale_after_s:
            warnings.warn(f"condt: removing a stale build lock of the CPU kernels ({lock}, "
                          f"{age:.0f} s old: the build that made it was killed)", RuntimeWarning,
                          stacklevel=2)
            lock.unlink(missing_ok=True)
            break
        time.sleep(1.0)
    so = build_dir / f"{name}.so"
    if so.exists() and so.stat().st_size == 0 and not lock.exists():
        so.unlink(missing_ok=True)  # an interrupted link: build it again


@functools.lru_cache(maxsize=1)
def _load() -> bool:
    if not get_settings().cpu_kernels:
        return False
    try:
        from torch.utils import cpp_extension

        if shutil.which("ninja") is None:  # the pip ninja sits beside this interpreter
            prepend_path(Path(sys.executable).parent)
        # the native build, then (where the compiler refuses this CPU's flag) a generic one
        builds = [_CFLAGS] + ([list(_COMMON)] if _CFLAGS != _COMMON else [])
        for i, flags in enumerate(builds):
            try:
                _build(cpp_extension, flags)
                break
            except Exception:  # noqa: BLE001 - the last one's error is the one reported
                if i == len(builds) - 1:
                    raise
        return hasattr(torch.ops.condt_cpu, "dropout")
    except Exception as e:  # noqa: BLE001 - any build failure means: use the PyTorch path
        warnings.warn(f"condt: the fused CPU kernels did not build ({type(e).__name__}: "
                      f"{str(e).strip().splitlines()[-1] if str(e).strip() else e}); training "
                      "uses the plain PyTorch path (slower, same maths). Install g++ to get them, "
                      "or set CONDT_CPU_KERNELS=0 to silence this.", RuntimeWarning, stacklevel=3)
        return False


def _build(cpp_extension, flags: list[str]) -> None:
    """Build (or load the cached build of) the kernels with `flags`; the name carries the CPU,
    the source, the flags and the environment."""
    src = hashlib.sha1(_SOURCE.read_bytes() + " ".join(flags).encode()).hexdigest()[:8]
    name = f"condt_cpu_{_cpu_fingerprint()}_{src}_{_environment_fingerprint()}"
    try:
        build_dir = Path(cpp_extension._get_build_directory(name, False))
        clear_stale_build(build_dir, name)
        built = (build_dir / f"{name}.so").exists()
    except Exception:  # noqa: BLE001 - a private helper; only the message depends on it
        built = True
    if not built:
        print("condt: compiling the fused CPU kernels (once per machine and version, about 10 s)",
              file=sys.stderr, flush=True)
    cpp_extension.load(name, sources=[str(_SOURCE)], is_python_module=False, verbose=False,
                       extra_cflags=flags, extra_ldflags=["-fopenmp"])


def available() -> bool:
    """Whether the kernels are built and loaded (builds them on the first call)."""
    return _load()


def usable(*ts: torch.Tensor) -> bool:
    """The kernels take CPU float32/bfloat16 tensors of one dtype (the entry points below make
    them contiguous), and only once they are built."""
    return (all(t.device.type == "cpu" and t.dtype == ts[0].dtype for t in ts)
            and ts[0].dtype in _DTYPES and available())


def draw_seed() -> int:
    """One 64-bit seed from torch's default generator (so torch.manual_seed governs the masks)."""
    return int(torch.empty((), dtype=torch.int64).random_(-(1 << 63), (1 << 63) - 1))


def apply_mask(x: torch.Tensor, seed: int, p: float) -> torch.Tensor:
    """x times the scale mask of (seed, p), no autograd: the forward and the backward alike."""
    return torch.ops.condt_cpu.dropout(x.contiguous(), seed, round(p * 65536),
                                       1.0 / (1.0 - effective_p(p)))


class _AddDropoutLayerNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y, gamma, beta, p, eps):
        seed = draw_seed() if p > 0 else 0
        args = (seed, round(p * 65536), 1.0 / (1.0 - effective_p(p)))
        x_new, h, mean, rstd = torch.ops.condt_cpu.add_dropout_ln(x, y, *args, gamma, beta, eps)
        ctx.args, ctx.has_x = args, x is not None
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(x_new, mean, rstd, gamma)
        return x_new, h

    @staticmethod
    def backward(ctx, g_x_new, g_h):
        x_new, mean, rstd, gamma = ctx.saved_tensors
        if g_h is None:
            g_h = torch.zeros_like(x_new)
        g_x, g_y, g_gamma, g_beta = torch.ops.condt_cpu.add_dropout_ln_backward(
            None if g_x_new is None else g_x_new.contiguous(), g_h.contiguous(), x_new, mean, rstd,
            gamma, *ctx.args, ctx.has_x)
        return (g_x if ctx.has_x else None), g_y, g_gamma, g_beta, None, None


def add_dropout_layer_norm(x: torch.Tensor | None, y: torch.Tensor, ln: torch.nn.LayerNorm,
                           p: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_new, h) = (x + dropout(y), ln(x_new)) in one pass; x None: x_new = dropout(y).

    The pre-LN block's residual joint. p = 0 is the plain add + LayerNorm. `ln` must have an
    fp32 affine weight and bias over the last dim (nn.LayerNorm's default)."""
    if x is not None:
        x = x.contiguous()
    return _AddDropoutLayerNorm.apply(x, y.contiguous(), ln.weight, ln.bias, p, ln.eps)


def layer_norm_usable(ln: torch.nn.LayerNorm) -> bool:
    return (ln.weight is not None and ln.bias is not None and len(ln.normalized_shape) == 1
            and ln.weight.dtype == ln.bias.dtype == torch.float32)


def relu_grad_bias(g: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(g where y > 0 else 0, its sum over all leading dims in fp32)."""
    return torch.ops.condt_cpu.relu_grad_bias(g.contiguous(), y.contiguous())


def inference_attention_usable(q: torch.Tensor) -> bool:
    """`causal_attention` takes CPU float32 (inference: no autograd through it)."""
    return q.device.type == "cpu" and q.dtype == torch.float32 and available()


def causal_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, offset: int) -> torch.Tensor:
    """softmax(q kᵀ/√d) v for q (B, H, Tq, d), k and v (B, H, T, d), query i at position
    offset + i seeing keys 0..offset + i (causal). Each query row is computed on its own in one
    fixed order, so its bits do not depend on the other rows, the keys past its own, or the
    threads: a row computed alone, or in a call of other rows, is the same (the evaluation's
    caches rely on that). Inference only (no backward)."""
    B, H, Tq, d = q.shape
    T = k.shape[2]
    flat = lambda t, n: t.reshape(B * H, n, d) if t.stride(-1) == 1 else t.contiguous().view(B * H, n, d)  # noqa: E731
    y = torch.ops.condt_cpu.causal_attention(flat(q, Tq), flat(k, T), flat(v, T), offset)
    return y.view(B, H, Tq, d)


def main() -> int:
    """`make setup`: build ahead, so that the first train step does not wait for the compiler."""
    ok = available()
    print(f"condt CPU kernels: {'built and loaded' if ok else 'not available (the PyTorch path runs)'}")
    return 0
