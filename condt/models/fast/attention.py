"""Attention with dropout on CPU: softmax(q kᵀ / √d + mask), the cheap dropout on the weights,
then @ v, with a hand-written backward.

This is what SDPA's math path computes on CPU whenever dropout is on, with three changes: the
dropout mask is `condt.models.fast.dropout`'s (or, where the fused CPU kernels run, their hashed
mask, recomputed in the backward instead of stored); the scaling and the mask are folded into
one `baddbmm`; and the backward takes every product with contiguous operands (`_Attention`).
With dropout off (evaluation, p = 0) the fast path keeps SDPA. On a CPU without native bf16,
bf16 attention computes in fp32 and rounds its output to bf16 (`capability.computes_bf16_in_fp32`).
"""

from __future__ import annotations

import math

import torch

from condt.models.fast import capability, kernels
from condt.models.fast.dropout import scale_mask


def manual_attention(training: bool, p: float) -> bool:
    """Whether attention runs `attention_with_dropout` rather than SDPA: training with dropout,
    and inference (grad off: evaluation, probes). SDPA's CPU kernel gives a one-row query other
    bits on the second thread than on the first (AMD EPYC, torch 2.13), so a batched evaluation
    would differ from one episode at a time; these products agree on both."""
    return (training and p > 0) or not torch.is_grad_enabled()


def additive_mask(allowed: torch.Tensor) -> torch.Tensor:
    """Bool "may attend" -> float 0 / -inf, to add to the scores."""
    return torch.zeros(allowed.shape, device=allowed.device).masked_fill_(~allowed, float("-inf"))


def attention_with_dropout(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                           mask: torch.Tensor | None, p: float) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) with dropout p on the weights, then @ v.

    q (B, H, Tq, hd), k and v (B, H, T, hd). `mask`: bool (True = may attend) or additive float,
    broadcastable to (B, H, Tq, T); None = causal. The fused CPU kernels' mask where they run."""
    B, H, Tq, hd = q.shape
    T = k.shape[-2]
    low = None
    if q.dtype == torch.bfloat16 and q.device.type == "cpu" and capability.probe().computes_bf16_in_fp32:
        # no native bf16 (an AVX2-only CPU): PyTorch's bf16 bmm is a slow fallback there, so the
        # products and the softmax run in fp32 on the bf16 inputs and the output is rounded to bf16
        low, q, k, v = q.dtype, q.float(), k.float(), v.float()
    if mask is None:  # plain causal over square scores
        idx = torch.arange(T, device=q.device)
        mask = idx[None, :] <= idx[:, None]
    if mask.dtype == torch.bool:
        mask = additive_mask(mask)
    mask = mask.to(q.dtype)
    if mask.dim() == 4:
        mask = mask.expand(B, H, Tq, T).reshape(B * H, Tq, T)
    q3, k3, v3 = (t.reshape(B * H, t.shape[2], hd) for t in (q, k, v))
    use_kernels = p > 0 and kernels.usable(q3)
    y = _Attention.apply(q3, k3, v3, mask, p, use_kernels).view(B, H, Tq, hd)
    return y if low is None else y.to(low)


class _Attention(torch.autograd.Function):
    """y = (softmax(q k^T α + mask) ⊙ D) v over (N, Tq, hd) x (N, T, hd); D = dropout's scale
    mask. The backward takes every product with contiguous operands: autograd's own backward
    of the same graph hit a slow bf16 `bmm` layout on CPU (5 ms of 0.5 ms per call)."""

    @staticmethod
    def forward(ctx, q, k, v, mask, p, use_kernels):
        alpha = 1.0 / math.sqrt(q.shape[-1])
        if q.dtype == torch.bfloat16:  # bf16 bmm is twice as fast on contiguous k and v (k^T, v^T
            k, v = k.contiguous(), v.contiguous()  # are then plain transposed views); fp32 is not
        probs = torch.baddbmm(mask, q, k.transpose(1, 2), alpha=alpha).softmax(dim=-1)
        drop = None
        ctx.seed = None
        if use_kernels:  # the mask is recomputed from the seed in the backward
            ctx.seed = kernels.draw_seed()
            dropped = kernels.apply_mask(probs, ctx.seed, p)
        elif p > 0:
            drop = scale_mask(probs.shape, p, probs.dtype, probs.device)
            dropped = probs * drop
        else:
            dropped = probs
        ctx.alpha, ctx.p = alpha, p
        ctx.save_for_backward(q, k, v, probs, drop, dropped)
        return torch.bmm(dropped, v)

    @staticmethod
    def backward(ctx, g):
        q, k, v, probs, drop, dropped = ctx.saved_tensors
        g = g.contiguous()
        g_v = torch.bmm(dropped.transpose(1, 2), g)
        g_probs = torch.bmm(g, v.transpose(1, 2) if v.is_contiguous() else v.transpose(1, 2).contiguous())
        if ctx.seed is not None:
            g_probs = kernels.apply_mask(g_probs, ctx.seed, ctx.p)
        elif drop is not None:
            g_probs.mul_(drop)
        g_scores = torch._softmax_backward_data(g_probs, probs, -1, probs.dtype).mul_(ctx.alpha)
        g_q = torch.bmm(g_scores, k)
        g_k = torch.bmm(g_scores.transpose(1, 2), q)
        return g_q, g_k, g_v, None, None, None
