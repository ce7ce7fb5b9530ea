"""The GPT of `condt.models.transformer` on CPU, fast: the same modules and parameters, and the
same block stack (`transformer.stack`, written once), with each op run by this package's pieces.

`forward(gpt, ...)` is what `GPT.forward` hands over to on CPU (`GPTConfig.fast`). The stack's
ops (`transformer.Ops`) are chosen here, in one place (`_stack`, `extend`):

- `FastOps`: every linear is `condt.models.fast.linear.linear` (oneDNN, bias and ReLU in the
  GEMM); dropout draws `condt.models.fast.dropout`'s cheap mask, and attention with dropout runs
  `condt.models.fast.attention` instead of SDPA (inference, causal, fp32: the C++ kernel);
- `FusedOps`: in training, where the fused CPU kernels built (`condt.models.fast.kernels`), every
  residual joint (dropout + add + LayerNorm) is one kernel each way, and so are ReLU's backward
  with the bias gradient and the dropout of attention's weights;
- `_GrowingWindow`: evaluation's growing window (`extend`), whose attention takes the older
  tokens' keys and values from before;
- under CPU autocast the whole block stack, the residual stream included, runs in the autocast
  dtype (LayerNorm and softmax still accumulate in fp32 inside their kernels; parameters stay
  fp32), where autocast alone keeps the stream in fp32 and casts it around every linear.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from condt.models import transformer
from condt.models.fast import kernels
from condt.models.fast.attention import additive_mask, attention_with_dropout, manual_attention
from condt.models.fast.dropout import dropout
from condt.models.fast.linear import linear
from condt.models.transformer import GPT, MLP, CausalSelfAttention


def uses_cpu_kernels(gpt: GPT, device: torch.device | str) -> bool:
    """Whether training `gpt` on `device` runs the fused CPU kernels (builds them on first call).

    Where they run, the same seed draws other dropout masks than without them."""
    return gpt.cfg.fast and torch.device(device).type == "cpu" and kernels.available()


def fused_joints(gpt: GPT, x: torch.Tensor) -> bool:
    """Training on CPU with the kernels: every residual joint is one `add_dropout_layer_norm`."""
    return (gpt.cfg.fast and gpt.training and kernels.usable(x)
            and all(kernels.layer_norm_usable(ln) for ln in _layer_norms(gpt)))


def forward(gpt: GPT, x: torch.Tensor, attn_mask: torch.Tensor | None, queries: slice | None,
            last_only: bool, first_qkv: torch.Tensor | None = None) -> torch.Tensor:
    """`GPT.forward` on CPU: x (B, T, C), `attn_mask` from `transformer.attention_mask` (or None,
    causal), the last layer computing only the positions `queries`; ln_f's output. `first_qkv`:
    the first block's projections, already computed (`first_qkv`)."""
    if attn_mask is not None and manual_attention(gpt.training, gpt.cfg.dropout):
        attn_mask = additive_mask(attn_mask)  # once for all layers (`attention_with_dropout`)
    if torch.is_autocast_enabled("cpu"):  # the whole block stack in the autocast dtype
        dt = torch.get_autocast_dtype("cpu")
        with torch.autocast("cpu", enabled=False):
            if attn_mask is not None and attn_mask.is_floating_point():
                attn_mask = attn_mask.to(dt)
            return _stack(gpt, x.to(dt), attn_mask, queries, last_only,
                          None if first_qkv is None else first_qkv.to(dt))
    return _stack(gpt, x, attn_mask, queries, last_only, first_qkv)


def first_qkv(gpt: GPT, x: torch.Tensor) -> torch.Tensor:
    """`GPT.first_qkv` on CPU: the first block's c_attn(ln_1(x)) as `forward` computes it."""
    attn = gpt.blocks[0].attn
    if torch.is_autocast_enabled("cpu"):
        with torch.autocast("cpu", enabled=False):
            x = x.to(torch.get_autocast_dtype("cpu"))
            return linear(gpt.blocks[0].ln_1(x), attn.c_attn.weight, attn.c_attn.bias)
    return linear(gpt.blocks[0].ln_1(x), attn.c_attn.weight, attn.c_attn.bias)


class FastOps(transformer.Ops):
    """The stack's ops on CPU: the fused linear, the cheap dropout, attention by
    `condt.models.fast.attention` or the C++ causal kernel (`attention`, `mlp` below)."""

    def dropout(self, y, drop):
        return dropout(y, drop.p, drop.training)

    def attention(self, attn, h, attn_mask, queries, qkv, layer):
        return attention(attn, h, attn_mask, queries=queries, resid_dropout=False, qkv=qkv)

    def mlp(self, m, h):
        return mlp(m, h, resid_dropout=False)


class FusedOps(FastOps):
    """Training with the C++ kernels: each residual joint (dropout + add + LayerNorm) is one kernel
    each way."""

    def join(self, x, y, drop, ln):
        return kernels.add_dropout_layer_norm(x, y, ln, drop.p)


FAST, FUSED = FastOps(), FusedOps()


def _stack(gpt: GPT, x: torch.Tensor, attn_mask: torch.Tensor | None, queries: slice | None,
           last_only: bool, first_qkv: torch.Tensor | None = None) -> torch.Tensor:
    """`transformer.stack` with this package's ops, the joints fused where `fused_joints`."""
    ops = FUSED if fused_joints(gpt, x) else FAST
    return transformer.stack(gpt, x, attn_mask, queries, last_only, first_qkv, ops)


def _layer_norms(gpt: GPT) -> list[nn.LayerNorm]:
    """The LayerNorm after each joint: ln_1, ln_2 of every block, then ln_f."""
    return [ln for b in gpt.blocks for ln in (b.ln_1, b.ln_2)] + [gpt.ln_f]


def attention(attn: CausalSelfAttention, x: torch.Tensor | None, attn_mask: torch.Tensor | None,
              queries: slice | None = None, resid_dropout: bool = True,
              qkv: torch.Tensor | None = None) -> torch.Tensor:
    """`CausalSelfAttention.forward` on CPU. `resid_dropout=False` leaves the output's dropout to
    the caller (the fused residual joint). `qkv`: c_attn(x), already computed."""
    q, k, v, mask, is_causal = attn.heads(x, attn_mask, queries, linear=linear, qkv=qkv)
    B, Tq, C = q.shape[0], q.shape[2], q.shape[1] * q.shape[3]
    offset = _causal_offset(queries, k.shape[2], Tq) if attn_mask is None else None
    if offset is not None and not torch.is_grad_enabled() and kernels.inference_attention_usable(q):
        # inference, causal, fp32: each query row on its own (`kernels.causal_attention`)
        y = kernels.causal_attention(q, k, v, offset)
    elif manual_attention(attn.training, attn.dropout):
        y = attention_with_dropout(q, k, v, mask, attn.dropout if attn.training else 0.0)
    else:
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal,
                                           dropout_p=attn.dropout if attn.training else 0.0)
    y = y.transpose(1, 2).reshape(B, Tq, C)
    y = linear(y, attn.c_proj.weight, attn.c_proj.bias)
    return dropout(y, attn.resid_drop.p, attn.resid_drop.training) if resid_dropout else y


def extend_usable(gpt: GPT, x: torch.Tensor) -> bool:
    """Whether `extend` runs for `gpt` on tokens like `x`: the CPU fast path, 2+ blocks, the C++
    kernels built (their attention keeps a row's bits in any call), fp32, no autocast."""
    return (gpt.cfg.fast and len(gpt.blocks) >= 2 and not torch.is_autocast_enabled("cpu")
            and all(p.dtype == torch.float32 for p in gpt.parameters())
            and kernels.inference_attention_usable(x))  # CPU, fp32, built


class _GrowingWindow(FastOps):
    """`extend`'s attention: a window of T tokens whose first P went through the blocks before.
    Block 0 takes every token's q, k, v as given; block i >= 1 computes its projections of the
    new tokens alone, keeps their keys and values (`new_kv`), and attends over the past's
    (`past[i - 1]`) with them; the last block computes its last query alone."""

    def __init__(self, gpt: GPT, T: int, P: int, past: list[torch.Tensor]) -> None:
        self.C, self.H, self.T, self.P, self.past = gpt.cfg.n_embd, gpt.cfg.n_head, T, P, past
        self.new_kv: list[torch.Tensor] = []

    def attention(self, attn, h, attn_mask, queries, qkv, layer):
        C, T, P = self.C, self.T, self.P
        if layer == 0:
            q, k, v, offset = qkv[:, P:, :C], qkv[:, :, C:2 * C], qkv[:, :, 2 * C:], P
        else:
            w, b = attn.c_attn.weight, attn.c_attn.bias
            if queries is not None:  # as `heads(queries=)`: the keys and values of all, one query
                kv = linear(h, w[C:], b[C:])
                q, offset = linear(h[:, queries], w[:C], b[:C]), T - 1
            else:
                qkv = linear(h, w, b)
                q, kv, offset = qkv[..., :C], qkv[..., C:], P
            self.new_kv.append(kv)
            k = torch.cat([self.past[layer - 1][..., :C], kv[..., :C]], 1)
            v = torch.cat([self.past[layer - 1][..., C:], kv[..., C:]], 1)
        B = q.shape[0]
        heads = lambda t: t.reshape(B, t.shape[1], self.H, C // self.H).transpose(1, 2)  # noqa: E731
        y = kernels.causal_attention(heads(q), heads(k), heads(v), offset)
        return linear(y.transpose(1, 2).reshape(B, y.shape[2], C), attn.c_proj.weight, attn.c_proj.bias)


def extend(gpt: GPT, x_new: torch.Tensor, first_qkv: torch.Tensor,
           past: list[torch.Tensor]) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The forward of a causal window from its new tokens alone, inference only: `transformer.stack`
    with the growing window's attention (`_GrowingWindow`).

    The window's first P tokens went through the blocks before; `past[i - 1]` (B, P, 2C) holds
    block i's keys and values of them (i = 1 .. L-1), `first_qkv` (B, T, 3C) the first block's
    q, k, v of all T tokens, `x_new` (B, T - P, C) the new tokens. Returns ln_f's output at
    position T-1, (B, C), as `GPT.forward(x, last_only=True, first_qkv=)` gives it, and each
    block's keys and values of the new tokens, [(B, T - P, 2C)] for blocks 1 .. L-1.

    Exact, bit for bit, while no token leaves the window (causal attention, per-token layers: an
    older token's outputs never change): every op acts per row and keeps a row's bits whatever
    the other rows (`kernels.causal_attention`; the GEMMs of 20+ rows; LayerNorm per row), so
    the new rows come out as in the full forward (tests/condt/test_evaluate.py). Requires
    `extend_usable`."""
    Tn, T = x_new.shape[1], first_qkv.shape[1]
    window = _GrowingWindow(gpt, T, T - Tn, past)
    out = transformer.stack(gpt, x_new, None, slice(Tn - 1, Tn), True, first_qkv, window)
    return out, window.new_kv


def _causal_offset(queries: slice | None, T: int, Tq: int) -> int | None:
    """The position of the first query when the queries are consecutive positions (all of them,
    or a slice such as the last one): query i then sees keys 0..offset + i. None otherwise."""
    if queries is None:
        return 0 if Tq == T else None
    start, stop, step = queries.indices(T)
    return start if step == 1 and stop - start == Tq else None


def mlp(m: MLP, x: torch.Tensor, resid_dropout: bool = True) -> torch.Tensor:
    """`MLP.forward` on CPU; a ReLU runs inside c_fc's kernel."""
    if isinstance(m.act, nn.ReLU):
        h = linear(x, m.c_fc.weight, m.c_fc.bias, relu=True)
    else:
        h = m.act(linear(x, m.c_fc.weight, m.c_fc.bias))
    y = linear(h, m.c_proj.weight, m.c_proj.bias)
    return dropout(y, m.drop.p, m.drop.training) if resid_dropout else y
