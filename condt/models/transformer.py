"""Causal GPT blocks in the nanoGPT style (spec §2.1, §3; paper Table 4).

The decision transformer builds the token sequence (embeddings + timestep embedding) outside;
this module only mixes it. There is no learned positional embedding here: positions come from
the timestep embedding, as in the DT code's GPT-2 with ``wpe`` removed.

Masking: causal, plus a key-padding mask for left-padded windows. A padded query whose allowed
keys are all padded would make softmax see only ``-inf`` and return NaN, so every query may
always attend to itself (the diagonal). Real queries never see padded keys, and padded outputs
are ignored by the loss, so this changes no real output.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import math

import torch
import torch.nn.functional as F
from torch import nn

from condt.config import ModelConfig
from condt.models import kernels
from condt.models.dropout import Dropout, scale_mask
from condt.models.linear import linear


@dataclass(frozen=True)
class GPTConfig:
    n_embd: int
    n_layer: int
    n_head: int
    dropout: float = 0.1
    activation: Literal["relu", "gelu"] = "relu"
    mlp_ratio: int = 4  # n_inner = 4 h (GPT-2 default, spec §2.1)
    fast_dropout: bool = True  # CPU: condt.models.dropout and _attention_with_dropout; False =
    # torch's bernoulli masks and SDPA (always so on other devices, where torch's own are fast)
    fused_linear: bool = True  # condt.models.linear (oneDNN bias/ReLU epilogue); False = F.linear
    # under CPU autocast, keep the residual stream in the autocast dtype too (LayerNorm and
    # softmax still accumulate in fp32 inside their kernels; parameters stay fp32)
    low_precision_stream: bool = True
    # CPU training: the fused C++ kernels of condt.models.kernels (dropout in one pass with a
    # hashed mask; ReLU's backward + the bias gradient; every residual joint, dropout + add +
    # LayerNorm, in one pass each way); used only where they built. False = the PyTorch ops
    cpu_kernels: bool = True

    def __post_init__(self) -> None:
        if self.n_embd % self.n_head != 0:
            raise ValueError(f"embed_dim ({self.n_embd}) must be divisible by n_head ({self.n_head})")
        if self.activation not in ("relu", "gelu"):
            raise ValueError(f"unknown activation '{self.activation}' (use 'relu' or 'gelu')")

    @classmethod
    def from_model_config(cls, cfg: ModelConfig) -> "GPTConfig":
        missing = [k for k in ("n_layer", "n_head", "activation") if getattr(cfg, k) is None]
        if missing:
            raise ValueError(f"ModelConfig fields {missing} are None: resolve the RunConfig with "
                             "condt.presets.resolve() before building a model")
        return cls(n_embd=cfg.embed_dim, n_layer=cfg.n_layer, n_head=cfg.n_head,
                   dropout=cfg.dropout, activation=cfg.activation)


def attention_mask(key_padding_mask: torch.Tensor) -> torch.Tensor:
    """(B, T) bool, True = real token  ->  (B, 1, T, T) bool, True = may attend.

    Causal and key-padding combined; the diagonal is always allowed so no row is fully masked.
    """
    T = key_padding_mask.shape[1]
    idx = torch.arange(T, device=key_padding_mask.device)
    causal = idx[None, :] <= idx[:, None]  # (T, T): key <= query
    allowed = (causal & key_padding_mask[:, None, :]) | (idx[None, :] == idx[:, None])
    return allowed[:, None]


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.n_head = cfg.n_head
        self.cfg = cfg
        self.dropout = cfg.dropout
        self.fused = cfg.fused_linear
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)  # fused q, k, v
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.resid_drop = Dropout(cfg.dropout, cfg.fast_dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                queries: slice | None = None, resid_dropout: bool = True) -> torch.Tensor:
        """x (B, T, C) -> (B, T, C), or (B, Tq, C) for the query positions `queries` only
        (keys and values still cover every position). `resid_dropout=False` leaves the output's
        dropout to the caller (the fused residual joint, `kernels.add_dropout_layer_norm`)."""
        B, T, C = x.shape
        if queries is not None:
            w_q, w_kv = self.c_attn.weight.split([C, 2 * C])
            b_q, b_kv = self.c_attn.bias.split([C, 2 * C])
            q = linear(x[:, queries], w_q, b_q, fused=self.fused)
            k, v = linear(x, w_kv, b_kv, fused=self.fused).split(C, dim=2)
            if attn_mask is not None:
                mask = attn_mask[..., queries, :]
            else:  # the causal rows of the chosen queries
                pos = torch.arange(T, device=x.device)
                mask = pos[None, :] <= pos[queries][:, None]
            is_causal = False
        else:
            q, k, v = linear(x, self.c_attn.weight, self.c_attn.bias, fused=self.fused).split(C, dim=2)
            mask = attn_mask
            is_causal = attn_mask is None
        Tq = q.shape[1]
        hd = C // self.n_head
        q = q.view(B, Tq, self.n_head, hd).transpose(1, 2)
        k = k.view(B, T, self.n_head, hd).transpose(1, 2)
        v = v.view(B, T, self.n_head, hd).transpose(1, 2)
        if manual_attention(self.cfg, self.training, x):
            y = _attention_with_dropout(q, k, v, mask, self.dropout, self.cfg.cpu_kernels)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal,
                                               dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, Tq, C)
        y = linear(y, self.c_proj.weight, self.c_proj.bias, fused=self.fused)
        return self.resid_drop(y) if resid_dropout else y


def manual_attention(cfg: GPTConfig, training: bool, x: torch.Tensor) -> bool:
    """Whether attention runs `_attention_with_dropout` (CPU training with the cheap dropout)
    rather than SDPA."""
    return training and cfg.dropout > 0 and cfg.fast_dropout and x.device.type == "cpu"


def additive_mask(allowed: torch.Tensor) -> torch.Tensor:
    """Bool "may attend" -> float 0 / -inf, to add to the scores."""
    return torch.zeros(allowed.shape, device=allowed.device).masked_fill_(~allowed, float("-inf"))


def _attention_with_dropout(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                            mask: torch.Tensor | None, p: float, use_kernels: bool = True) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) with the cheap dropout on the weights, then @ v: what
    SDPA's math path computes on CPU with dropout, but with `condt.models.dropout`'s mask, the
    scaling and masking folded into one `baddbmm`, and a hand-written backward (`_Attention`).
    `mask`: bool (True = may attend) or additive float, broadcastable to (B, H, Tq, T); None =
    causal."""
    B, H, Tq, hd = q.shape
    T = k.shape[-2]
    if mask is None:  # plain causal over square scores
        idx = torch.arange(T, device=q.device)
        mask = idx[None, :] <= idx[:, None]
    if mask.dtype == torch.bool:
        mask = additive_mask(mask)
    mask = mask.to(q.dtype)
    if mask.dim() == 4:
        mask = mask.expand(B, H, Tq, T).reshape(B * H, Tq, T)
    q3, k3, v3 = (t.reshape(B * H, t.shape[2], hd) for t in (q, k, v))
    use_kernels = use_kernels and p > 0 and kernels.usable(q3)
    return _Attention.apply(q3, k3, v3, mask, p, use_kernels).view(B, H, Tq, hd)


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


class MLP(nn.Module):
    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        inner = cfg.mlp_ratio * cfg.n_embd
        self.c_fc = nn.Linear(cfg.n_embd, inner)
        self.relu = cfg.activation == "relu"
        self.act = nn.ReLU() if self.relu else nn.GELU()
        self.c_proj = nn.Linear(inner, cfg.n_embd)
        self.drop = Dropout(cfg.dropout, cfg.fast_dropout)
        self.fused = cfg.fused_linear
        self.use_kernels = cfg.cpu_kernels

    def forward(self, x: torch.Tensor, resid_dropout: bool = True) -> torch.Tensor:
        if self.relu:  # ReLU inside c_fc's kernel
            h = linear(x, self.c_fc.weight, self.c_fc.bias, relu=True, fused=self.fused,
                       use_kernels=self.use_kernels)
        else:
            h = self.act(linear(x, self.c_fc.weight, self.c_fc.bias, fused=self.fused))
        y = linear(h, self.c_proj.weight, self.c_proj.bias, fused=self.fused)
        return self.drop(y) if resid_dropout else y


class Block(nn.Module):
    """Pre-LN block: x += Attn(LN1 x); x += MLP(LN2 x)."""

    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                queries: slice | None = None) -> torch.Tensor:
        if queries is not None:  # only these positions' outputs are needed after this block
            x = x[:, queries] + self.attn(self.ln_1(x), attn_mask, queries=queries)
        else:
            x = x + self.attn(self.ln_1(x), attn_mask)
        return x + self.mlp(self.ln_2(x))


class GPT(nn.Module):
    """Stack of causal blocks over already-embedded tokens; final ``ln_f``."""

    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.drop = Dropout(cfg.dropout, cfg.fast_dropout)  # GPT-2's embd_pdrop on the input embeddings
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.apply(_init_weights)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor | None = None,
                last_only: bool = False, outputs: slice | None = None) -> torch.Tensor:
        """x (B, T, C); key_padding_mask (B, T) bool, True = real.

        Returns (B, T, C); (B, C) for position T-1 when `last_only`; (B, Tq, C) for the positions
        `outputs` (e.g. every state token). The last layer then computes attention queries and
        the MLP for those positions alone: the same result as the full pass, less work (in
        training the DT loss reads only the state tokens, a third or half of the sequence).
        """
        attn_mask = attention_mask(key_padding_mask) if key_padding_mask is not None else None
        if attn_mask is not None and manual_attention(self.cfg, self.training, x):
            attn_mask = additive_mask(attn_mask)  # once for all layers (`_attention_with_dropout`)
        T = x.shape[1]
        queries = slice(T - 1, T) if last_only else outputs
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu") and self.cfg.low_precision_stream:
            # the whole block stack in the autocast dtype (see GPTConfig.low_precision_stream)
            dt = torch.get_autocast_dtype("cpu")
            with torch.autocast("cpu", enabled=False):
                if attn_mask is not None and attn_mask.is_floating_point():
                    attn_mask = attn_mask.to(dt)
                return self._blocks(x.to(dt), attn_mask, queries, last_only)
        return self._blocks(x, attn_mask, queries, last_only)

    def _blocks(self, x: torch.Tensor, attn_mask: torch.Tensor | None, queries: slice | None,
                last_only: bool) -> torch.Tensor:
        if self._fused_joints(x):
            return self._fused_blocks(x, attn_mask, queries, last_only)
        x = self.drop(x)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, attn_mask, queries=queries if i == last else None)
        x = self.ln_f(x)
        return x[:, -1] if last_only else x

    def _fused_joints(self, x: torch.Tensor) -> bool:
        """Training on CPU with the kernels: every residual joint is one `add_dropout_ln` call."""
        return (self.training and self.cfg.cpu_kernels and kernels.usable(x)
                and all(kernels.layer_norm_usable(ln) for ln in self._layer_norms()))

    def _layer_norms(self) -> list[nn.LayerNorm]:
        """The LayerNorm after each joint: ln_1, ln_2 of every block, then ln_f."""
        return [ln for b in self.blocks for ln in (b.ln_1, b.ln_2)] + [self.ln_f]

    def _fused_blocks(self, x: torch.Tensor, attn_mask: torch.Tensor | None, queries: slice | None,
                      last_only: bool) -> torch.Tensor:
        """The same stack as `_blocks` (embedding dropout, x += drop(attn(ln_1 x)),
        x += drop(mlp(ln_2 x)), ln_f), with each dropout + add + LayerNorm fused."""
        p = self.cfg.dropout
        lns = self._layer_norms()
        x, h = kernels.add_dropout_layer_norm(None, x, lns[0], p)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            q = queries if i == last else None
            a = block.attn(h, attn_mask, queries=q, resid_dropout=False)
            x, h = kernels.add_dropout_layer_norm(x if q is None else x[:, q], a, lns[2 * i + 1], p)
            x, h = kernels.add_dropout_layer_norm(x, block.mlp(h, resid_dropout=False), lns[2 * i + 2], p)
        return h[:, -1] if last_only else h


def _init_weights(module: nn.Module) -> None:
    """GPT-2 init: Linear N(0, 0.02) with zero bias; LayerNorm keeps 1/0 (spec §2.1)."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
