"""Dropout whose mask costs a fifth of `torch.nn.Dropout`'s on CPU.

ATen's CPU `bernoulli_` draws one 32-bit Mersenne-Twister number per element (one thread), which
measured here made dropout ~20 % of the gym DT train step. This module draws one 64-bit word per
*four* elements and compares each 16-bit chunk with a threshold: the drop probability becomes
``round(p * 65536) / 65536`` (p = 0.1 -> 0.1000061) and the kept values are scaled by the
reciprocal of that effective keep probability, so the expectation is exact. The words come from
torch's default generator (`torch.manual_seed` and `torch.get_rng_state` cover it, as for
`nn.Dropout`), so runs and resumed checkpoints stay reproducible.

The chunks of `random_(-2**63, 2**63 - 1)` are uniform 16-bit integers (plain `random_()` leaves
the top bit of every word 0, which would bias one chunk in four).

The fast path applies `dropout` where the plain GPT has its `nn.Dropout` modules (with their `p`
and `training`); where the fused CPU kernels run (`condt.models.fast.kernels`), the GPT's
dropouts are part of its residual joints instead (`condt.models.fast.blocks`), and attention's
weights use the kernels' hashed mask.
"""

from __future__ import annotations

import math

import torch

_LEVELS = 1 << 16


def drop_threshold(p: float) -> int:
    """The int16 threshold t: an element is dropped when its chunk < t."""
    return -(_LEVELS // 2) + round(p * _LEVELS)


def effective_p(p: float) -> float:
    return round(p * _LEVELS) / _LEVELS


def keep_mask(shape: torch.Size | tuple[int, ...], p: float,
              device: torch.device | str = "cpu") -> torch.Tensor:
    """Bool tensor of `shape`, True with probability 1 - effective_p(p)."""
    n = math.prod(shape)
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device)
    words.random_(-(1 << 63), (1 << 63) - 1)
    return words.view(torch.int16)[:n].ge(drop_threshold(p)).view(shape)


_SAME_SIZE_INT = {2: torch.int16, 4: torch.int32, 8: torch.int64}


def scale_mask(shape: torch.Size | tuple[int, ...], p: float, dtype: torch.dtype,
               device: torch.device | str = "cpu") -> torch.Tensor:
    """`keep_mask` as a `dtype` tensor of 0 and 1 / (1 - effective_p(p)).

    Built as integers holding the bit pattern of the scale, then viewed as `dtype`: converting
    a bool tensor to bf16 is a slow path on CPU (0.44 ms vs 0.05 ms for 64 x 59 x 128 here). In
    bf16 the scale itself is rounded to bf16 (1/0.9 -> 1.109375), as any bf16 multiply would."""
    keep = keep_mask(shape, p, device)
    scale = torch.tensor(1.0 / (1.0 - effective_p(p)), dtype=dtype)
    if not dtype.is_floating_point or dtype.itemsize not in _SAME_SIZE_INT:
        return keep.to(dtype) * scale.item()
    as_int = _SAME_SIZE_INT[dtype.itemsize]
    bits = scale.view(as_int).item()
    return (keep.to(as_int) * bits).view(dtype)


def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """Inverted dropout with `keep_mask`; the identity when not training or p == 0."""
    if not training or p <= 0.0:
        return x
    if effective_p(p) >= 1.0:
        return x * 0
    # one scaled mask, saved by autograd for the backward (g * mask)
    return x * scale_mask(x.shape, p, x.dtype, x.device)
