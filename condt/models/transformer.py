"""Causal GPT blocks in the nanoGPT style (paper Table 4).

The decision transformer builds the token sequence (embeddings + timestep embedding) outside;
this module only mixes it. There is no learned positional embedding here: positions come from
the timestep embedding, as in the DT code's GPT-2 with ``wpe`` removed.

Masking: causal, plus a key-padding mask for left-padded windows. A padded query whose allowed
keys are all padded would make softmax see only ``-inf`` and return NaN, so every query may
always attend to itself (the diagonal). Real queries never see padded keys, and padded outputs
are ignored by the loss, so this changes no real output.

This file is the whole model, in plain PyTorch. On CPU, by default, `GPT.forward` hands these
same modules to the CPU fast path (in one marked place), which computes the same model faster:
fused oneDNN linears, cheaper dropout masks, a bf16 residual stream under autocast, and fused C++
kernels where they build. `GPTConfig(fast=False)`, or any other device, runs the code below.

The arrow points one way: `condt.models.fast` imports this module and installs its forward here
(`install_cpu_forward`) when it is imported, which `condt.models` does; this module never imports
the fast path.

Evaluation may pass the first block's q, k, v in (`GPT.first_qkv`, `GPT.forward(first_qkv=)`):
the tokens are embedded outside the GPT with their own timestep and no position in the window,
so the first block's LayerNorm and projections are per token, and a rolling window can compute
each token's once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch
import torch.nn.functional as F
from torch import nn

from condt.config import ModelConfig

# GPT.forward and GPT.first_qkv on CPU, installed by condt.models.fast (None until then: the
# plain path runs)
_cpu_forward: Callable[..., torch.Tensor] | None = None
_cpu_first_qkv: Callable[..., torch.Tensor] | None = None


def install_cpu_forward(forward: Callable[..., torch.Tensor],
                        first_qkv: Callable[..., torch.Tensor]) -> None:
    """Make `forward(gpt, x, attn_mask, queries, last_only, first_qkv)` compute `GPT.forward`, and
    `first_qkv(gpt, x)` `GPT.first_qkv`, on CPU when ``GPTConfig.fast`` is on (`condt.models.fast`
    installs itself on import)."""
    global _cpu_forward, _cpu_first_qkv
    _cpu_forward, _cpu_first_qkv = forward, first_qkv


@dataclass(frozen=True)
class GPTConfig:
    n_embd: int
    n_layer: int
    n_head: int
    dropout: float = 0.1
    activation: Literal["relu", "gelu"] = "relu"
    mlp_ratio: int = 4  # n_inner = 4 h (GPT-2 default, as the gym DT code)
    # CPU: run through condt.models.fast (the same maths, faster; its dropout masks differ from
    # torch's for the same seed, and under autocast its residual stream stays in bf16). False, or
    # any other device: the plain PyTorch of this file
    fast: bool = True

    def __post_init__(self) -> None:
        if self.n_embd % self.n_head != 0:
            raise ValueError(f"embed_dim ({self.n_embd}) must be divisible by n_head ({self.n_head})")
        if self.activation not in ("relu", "gelu"):
            raise ValueError(f"unknown activation '{self.activation}' (use 'relu' or 'gelu')")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {self.dropout}")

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
        self.dropout = cfg.dropout
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)  # fused q, k, v
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor | None, attn_mask: torch.Tensor | None,
                queries: slice | None = None, qkv: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, C) -> (B, T, C), or (B, Tq, C) for the query positions `queries` only
        (keys and values still cover every position). `qkv` (B, T, 3C): c_attn(x) already
        computed (x is then unused). With its output's dropout, as in the block."""
        return self.resid_drop(PLAIN.attention(self, x, attn_mask, queries, qkv, 0))

    def heads(self, x: torch.Tensor | None, attn_mask: torch.Tensor | None,
              queries: slice | None = None, linear=F.linear, qkv: torch.Tensor | None = None):
        """(q, k, v, mask, is_causal): the projections split into heads, (B, n_head, T, C/n_head)
        (q only at `queries`), and the mask SDPA takes. `linear(x, w, b)` makes the projections
        (the CPU fast path passes its own); `qkv` (B, T, 3C) is their output already computed
        (every position's queries)."""
        if qkv is not None:
            if queries is not None:
                raise ValueError("precomputed q, k, v hold every position's queries; pass queries=None")
            B, T, C = qkv.shape[0], qkv.shape[1], qkv.shape[2] // 3
            q, k, v = qkv.split(C, dim=2)
            mask = attn_mask
            is_causal = attn_mask is None
        elif queries is not None:
            B, T, C = x.shape
            w_q, w_kv = self.c_attn.weight.split([C, 2 * C])
            b_q, b_kv = self.c_attn.bias.split([C, 2 * C])
            q = linear(x[:, queries], w_q, b_q)
            k, v = linear(x, w_kv, b_kv).split(C, dim=2)
            if attn_mask is not None:
                mask = attn_mask[..., queries, :]
            else:  # the causal rows of the chosen queries
                pos = torch.arange(T, device=x.device)
                mask = pos[None, :] <= pos[queries][:, None]
            is_causal = False
        else:
            B, T, C = x.shape
            q, k, v = linear(x, self.c_attn.weight, self.c_attn.bias).split(C, dim=2)
            mask = attn_mask
            is_causal = attn_mask is None
        hd = C // self.n_head
        q = q.view(B, q.shape[1], self.n_head, hd).transpose(1, 2)
        k = k.view(B, T, self.n_head, hd).transpose(1, 2)
        v = v.view(B, T, self.n_head, hd).transpose(1, 2)
        return q, k, v, mask, is_causal


class MLP(nn.Module):
    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        inner = cfg.mlp_ratio * cfg.n_embd
        self.c_fc = nn.Linear(cfg.n_embd, inner)
        self.act = nn.ReLU() if cfg.activation == "relu" else nn.GELU()
        self.c_proj = nn.Linear(inner, cfg.n_embd)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(PLAIN.mlp(self, x))


class Block(nn.Module):
    """Pre-LN block: x += Attn(LN1 x); x += MLP(LN2 x). Its computation is `stack`'s loop body
    (a block alone: ``stack`` over a one-block GPT)."""

    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = MLP(cfg)


class Ops:
    """How each op of `stack` runs: here in plain PyTorch (any device). The CPU fast path
    (`condt.models.fast.blocks`) subclasses it: its linear and dropout, fused residual joints in
    training, and the growing window's attention in evaluation; the stack itself is the same.

    - ``join(x, y, drop, ln)``: the residual joint, ``x + drop(y)`` (x None: ``drop(y)``, the
      embeddings), and ``ln`` of it, which the next op reads (None for no ``ln``): (x, h); its
      dropout is ``dropout(y, drop)``;
    - ``attention(attn, h, attn_mask, queries, qkv, layer)``: c_proj(attention(h)), its output's
      dropout left to the joint; ``qkv``: c_attn(h), already computed; ``layer``: the block's
      index;
    - ``mlp(m, h)``: c_proj(act(c_fc(h))), its dropout left to the joint.
    """

    def join(self, x: torch.Tensor | None, y: torch.Tensor, drop: nn.Dropout,
             ln: nn.LayerNorm | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        y = self.dropout(y, drop)
        x = y if x is None else x + y
        return x, None if ln is None else ln(x)

    def dropout(self, y: torch.Tensor, drop: nn.Dropout) -> torch.Tensor:
        """`drop`'s dropout (its p, its training flag) of `y`."""
        return drop(y)

    def attention(self, attn: CausalSelfAttention, h: torch.Tensor | None,
                  attn_mask: torch.Tensor | None, queries: slice | None, qkv: torch.Tensor | None,
                  layer: int) -> torch.Tensor:
        q, k, v, mask, is_causal = attn.heads(h, attn_mask, queries, qkv=qkv)
        B, C = q.shape[0], q.shape[1] * q.shape[3]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal,
                                           dropout_p=attn.dropout if attn.training else 0.0)
        return attn.c_proj(y.transpose(1, 2).reshape(B, q.shape[2], C))

    def mlp(self, m: MLP, h: torch.Tensor) -> torch.Tensor:
        return m.c_proj(m.act(m.c_fc(h)))


PLAIN = Ops()


def stack(gpt: GPT, x: torch.Tensor, attn_mask: torch.Tensor | None, queries: slice | None,
          last_only: bool, first_qkv: torch.Tensor | None, ops: Ops) -> torch.Tensor:
    """The GPT's block stack, the one place it is written: embedding dropout, then per block
    x += drop(attn(ln_1 x)) and x += drop(mlp(ln_2 x)), then ln_f; each LayerNorm is taken at the
    joint before it (the next block's ln_1, after the last block ln_f), so a fused joint is one op.
    The last block computes only the positions `queries` (its keys and values still cover all);
    `first_qkv` is the first block's c_attn(ln_1 x), already computed. `ops` says how each op runs."""
    blocks = gpt.blocks
    after = [b.ln_1 for b in blocks[1:]] + [gpt.ln_f]  # the LayerNorm after each block
    x, h = ops.join(None, x, gpt.drop, None if first_qkv is not None else blocks[0].ln_1)
    last = len(blocks) - 1
    for i, block in enumerate(blocks):
        q = queries if i == last else None
        a = ops.attention(block.attn, h, attn_mask, q, first_qkv if i == 0 else None, i)
        x, h = ops.join(x if q is None else x[:, q], a, block.attn.resid_drop, block.ln_2)
        x, h = ops.join(x, ops.mlp(block.mlp, h), block.mlp.drop, after[i])
    return h[:, -1] if last_only else h


class GPT(nn.Module):
    """Stack of causal blocks over already-embedded tokens; final ``ln_f``."""

    def __init__(self, cfg: GPTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.drop = nn.Dropout(cfg.dropout)  # GPT-2's embd_pdrop on the input embeddings
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.apply(_init_weights)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor | None = None,
                last_only: bool = False, outputs: slice | None = None,
                first_qkv: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, C); key_padding_mask (B, T) bool, True = real.

        Returns (B, T, C); (B, C) for position T-1 when `last_only`; (B, Tq, C) for the positions
        `outputs` (e.g. every state token). The last layer then computes attention queries and
        the MLP for those positions alone: the same result as the full pass, less work (in
        training the DT loss reads only the state tokens, a third or half of the sequence).
        `first_qkv` (B, T, 3C): `first_qkv(x)`, already computed (evaluation only: the first block
        must not be the last, and nothing may drop out).
        """
        if first_qkv is not None and (self.training and self.cfg.dropout > 0 or len(self.blocks) < 2):
            raise ValueError("first_qkv needs eval mode (no dropout before the first block) and at "
                             "least 2 blocks (the last computes only its queries' positions)")
        attn_mask = attention_mask(key_padding_mask) if key_padding_mask is not None else None
        T = x.shape[1]
        queries = slice(T - 1, T) if last_only else outputs
        # ---- the CPU fast path: these same modules, computed by condt/models/fast/ -------------
        if self._cpu_fast(x):
            return _cpu_forward(self, x, attn_mask, queries, last_only, first_qkv)
        # ---- plain PyTorch ---------------------------------------------------------------------
        return stack(self, x, attn_mask, queries, last_only, first_qkv, PLAIN)

    def first_qkv(self, x: torch.Tensor) -> torch.Tensor:
        """(..., C) -> (..., 3C): the first block's c_attn(ln_1(x)), per token, as `forward`
        computes it, for `forward(first_qkv=)`."""
        if self._cpu_fast(x):
            return _cpu_first_qkv(self, x)
        attn = self.blocks[0].attn
        return F.linear(self.blocks[0].ln_1(x), attn.c_attn.weight, attn.c_attn.bias)

    def _cpu_fast(self, x: torch.Tensor) -> bool:
        return self.cfg.fast and x.device.type == "cpu" and _cpu_forward is not None


def _init_weights(module: nn.Module) -> None:
    """GPT-2 init: Linear N(0, 0.02) with zero bias; LayerNorm keeps 1/0, as the gym DT code's GPT-2."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
