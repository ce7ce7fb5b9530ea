"""`linear(x, w, b, relu)`: one oneDNN kernel for matmul + bias (+ ReLU) on CPU.

`F.linear` on CPU is `addmm`, which first copies the bias into every row of the output and then
accumulates the GEMM into it; a following `F.relu` is one more pass over a freshly allocated
tensor. Both are memory-bound passes over the largest activations of the block (B·T x 4h).
oneDNN's linear applies bias and ReLU inside the GEMM's write-out. Measured here, one thread,
3840 x 128 -> 512: fp32 8.4 -> 3.7 ms, bf16 1.3 -> 0.5 ms for linear + ReLU.

The backward is the usual one (ReLU's mask from the saved output), written with plain matmuls
(on AMD CPUs with AVX-512 the fp32 input gradient g·W with oneDNN's linear, and the weight and
bias gradients with oneDNN's backward-weights primitive: `capability`'s docstring); with the
fused CPU kernels (`condt.models.fast.kernels`) ReLU's backward and the bias gradient are one
pass.
Under CPU autocast the input is cast to the autocast dtype first, as autocast's own linear does;
parameters in another dtype than the input (fp32 under autocast or the bf16 stream) are cast
inside the autograd function, and their gradients leave it in the parameters' dtype. Anywhere
the kernel is unavailable (another device, a torch without oneDNN) this is exactly `F.linear`
(+ `F.relu`).

Which dtypes the kernel runs in is decided once per CPU by `condt.models.fast.capability`: oneDNN
has no bf16 inner product on an AVX2-only x86 CPU (it raises "could not create a primitive
descriptor"), and one line on stderr says so. There bf16 takes its products in fp32
(`_Fp32ComputedLinear`): the operands rounded to bf16 as autocast rounds them, upcast, one fp32
oneDNN GEMM (+ bias, + ReLU), and the result rounded to bf16; the backward's three products
likewise. That is the arithmetic of a bf16 GEMM (bf16 operands, fp32 accumulation, a bf16
result), up to the order of the sums, at fp32 GEMM speed: PyTorch's own bf16 GEMM on such a CPU
is a fallback several times slower than fp32 (docs/performance.md). With native bf16 but no
fused kernel, and on any CPU with `capability.FAST_BF16_LINEAR` off, bf16 takes the plain path,
`F.linear` on bf16 operands (the parameters cast to the input's dtype, as autocast casts them)
+ `F.relu`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from condt.models.fast import capability, kernels

_POINTWISE = (getattr(torch.ops.mkldnn, "_linear_pointwise", None) if torch.backends.mkldnn.is_available()
              else None)


class _FusedLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, relu: bool) -> torch.Tensor:
        # parameters in another dtype (fp32 under bf16) are cast here rather than by autograd's
        # `.to`: the same casts and gradients, two autograd nodes fewer per layer
        ctx.w_dtype = w.dtype
        ctx.b_dtype = None if b is None else b.dtype
        w = w.to(x.dtype)
        b = None if b is None else b.to(x.dtype)
        y = _POINTWISE(x, w, b, "relu" if relu else "none", [], "")
        ctx.relu = relu
        ctx.kernels = relu and b is not None and kernels.usable(x)
        ctx.has_bias = b is not None
        ctx.onednn_gx = x.dtype == torch.float32 and capability.probe().onednn_input_grad
        ctx.onednn_gw = x.dtype == torch.float32 and capability.probe().onednn_weight_grad
        ctx.save_for_backward(x, w, y if relu else None)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, w, y = ctx.saved_tensors
        gb = None
        if ctx.kernels:  # ReLU's backward and the bias gradient in one pass
            g, gb = kernels.relu_grad_bias(g, y)  # gb in fp32, cast to the bias's dtype below
        elif ctx.relu:
            g = torch.ops.aten.threshold_backward(g, y, 0)
        g2 = g.reshape(-1, g.shape[-1])
        gx = gw = None
        if ctx.needs_input_grad[0] and ctx.onednn_gx:  # g·W as oneDNN's linear with weight Wᵀ
            gx = _POINTWISE(g2, w.t().contiguous(), None, "none", [], "").view(x.shape)
        elif ctx.needs_input_grad[0]:
            gx = (g2 @ w).view(x.shape)
        x2 = x.reshape(-1, x.shape[-1])
        need_gb = ctx.has_bias and gb is None and ctx.needs_input_grad[2]
        if ctx.needs_input_grad[1] and ctx.onednn_gw:  # gᵀ·x (and the bias's) from oneDNN
            gw, gb_onednn = capability.onednn_backward_weights(g2, x2, w, bias=need_gb)
            gb = gb_onednn if need_gb else gb
        elif ctx.needs_input_grad[1]:
            gw = g2.t() @ x2
        if gb is None and need_gb:
            gb = g2.sum(0)
        gw = None if gw is None else gw.to(ctx.w_dtype)
        gb = None if gb is None else gb.to(ctx.b_dtype)
        return gx, gw, gb, None


class _Fp32ComputedLinear(torch.autograd.Function):
    """A bf16 linear (+ ReLU) whose products run as fp32 GEMMs on the bf16-rounded operands, each
    result rounded to bf16: for CPUs without native bf16 (module docstring)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None, relu: bool) -> torch.Tensor:
        ctx.w_dtype = w.dtype
        ctx.b_dtype = None if b is None else b.dtype
        w32 = w.to(x.dtype).float()  # rounded to bf16 as autocast's cast rounds it, then exact
        b32 = None if b is None else b.to(x.dtype).float()
        y = _POINTWISE(x.float(), w32, b32, "relu" if relu else "none", [], "").to(x.dtype)
        ctx.relu, ctx.has_bias = relu, b is not None
        ctx.save_for_backward(x, w32, y if relu else None)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        x, w32, y = ctx.saved_tensors
        if ctx.relu:
            g = torch.ops.aten.threshold_backward(g, y, 0)
        g32 = g.reshape(-1, g.shape[-1]).float()
        low = x.dtype
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = (g32 @ w32).to(low).view(x.shape)
        if ctx.needs_input_grad[1]:  # a bf16 GEMM's result, then the parameter's dtype
            gw = (g32.t() @ x.reshape(-1, x.shape[-1]).float()).to(low).to(ctx.w_dtype)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            gb = g32.sum(0).to(low).to(ctx.b_dtype)
        return gx, gw, gb, None


def fused_available(x: torch.Tensor) -> bool:
    return _POINTWISE is not None and x.device.type == "cpu"


def linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None,
           relu: bool = False) -> torch.Tensor:
    """F.linear(x, w, b), then ReLU if `relu`; one fused kernel on CPU (and, where the fused CPU
    kernels run, ReLU's backward fused with the bias gradient: `condt.models.fast.kernels`)."""
    if fused_available(x):
        autocast = torch.is_autocast_enabled("cpu")
        if autocast:
            x = x.to(torch.get_autocast_dtype("cpu"))
        # the kernel runs in x's dtype: the parameters are cast to it inside (a low-precision
        # stream with fp32 parameters, or autocast's cast)
        ok = x.dtype in (torch.float32, torch.bfloat16, torch.float16) and w.is_floating_point()
        if ok and capability.fused_linear(x.dtype):  # a cached look-up: probed once per CPU
            if autocast:
                with torch.autocast("cpu", enabled=False):
                    return _FusedLinear.apply(x.contiguous(), w.contiguous(), b, relu)
            return _FusedLinear.apply(x.contiguous(), w.contiguous(), b, relu)
        if ok and x.dtype == torch.bfloat16 and capability.probe().computes_bf16_in_fp32:
            with torch.autocast("cpu", enabled=False):
                return _Fp32ComputedLinear.apply(x.contiguous(), w, b, relu)
        if ok and w.dtype != x.dtype:  # the plain path of this CPU: a low-precision stream
            w = w.to(x.dtype)  # (autocast off) with fp32 parameters, cast as autocast would
            b = None if b is None else b.to(x.dtype)
    y = F.linear(x, w, b)
    return F.relu(y) if relu else y
