"""The CPU fast path of the GPT: the same model as `condt.models.transformer`, faster on CPU.

`GPT.forward` hands over to `forward` here when ``GPTConfig.fast`` is on (the default) and the
input is on CPU (importing this package installs it: `transformer.install_cpu_forward`); with
``fast=False``, or on any other device, the plain PyTorch of `transformer.py` runs. Both use the
same modules, parameters and maths (tested equal in tests/condt/test_fast_paths.py and
test_kernels.py); they differ in the dropout masks a seed draws and, under bf16 autocast, in the
residual stream's dtype (bf16 here, fp32 there).

    blocks.py       the GPT's stack on CPU: attention and MLP with the fused linear, the bf16
                    stream under autocast, the residual joints fused in training
    attention.py    attention with dropout (baddbmm, softmax, dropout, bmm) and its backward
    linear.py       oneDNN linear with bias (+ ReLU) in the GEMM's write-out
    dropout.py      the cheap dropout mask (four 16-bit chunks per random int64)
    kernels.py      builds and loads cpu_kernels.cpp (fused C++ kernels), with a PyTorch fallback
    capability.py   what this CPU runs (probed once): the fused linear per dtype, the ISA, bf16

Measurements: docs/performance.md. ``CONDT_CPU_KERNELS=0`` turns the C++ kernels off (the rest
of the fast path stays on).
"""

from condt.models import transformer
from condt.models.fast.blocks import first_qkv, forward, fused_joints, uses_cpu_kernels

transformer.install_cpu_forward(forward, first_qkv)

__all__ = ["first_qkv", "forward", "fused_joints", "uses_cpu_kernels"]
