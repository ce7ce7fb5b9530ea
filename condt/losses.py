"""Losses: L_DT (Eq. 1), L_SimRCRL (Eq. 4), the reference code's NT-Xent, L_RCRL (Eq. 2).

How NT-Xent differs from Eq. 4: docs/fidelity.md item 2. All are written as tensor ops (no Python
loops, no host syncs) and are stable via logsumexp.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F


def dt_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
            discrete: bool = False) -> torch.Tensor:
    """Eq. 1, averaged over non-padded steps.

    Continuous: pred and target (..., act_dim); the mean of (â − a)² over every non-padded
    (step, action-dim) entry. Discrete: pred logits (..., n_actions), target (...) long; the mean
    cross-entropy over non-padded steps. mask (...) bool/0-1, True = real step; None = all real.
    """
    if discrete:
        if target.dim() == pred.dim() and target.shape[-1] == 1:
            target = target.squeeze(-1)
        if tuple(target.shape) != tuple(pred.shape[:-1]):
            raise ValueError(f"discrete dt_loss: logits {tuple(pred.shape)} need targets "
                             f"{tuple(pred.shape[:-1])}, got {tuple(target.shape)}")
    elif pred.shape != target.shape:
        raise ValueError(f"dt_loss: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    if mask is not None and tuple(mask.shape) != tuple(pred.shape[:-1]):
        raise ValueError(f"dt_loss: mask must be {tuple(pred.shape[:-1])}, got {tuple(mask.shape)}")

    if discrete:
        if mask is not None:
            target = torch.where(mask.bool(), target, 0)  # padded ids may be out of range
        per_step = F.cross_entropy(pred.reshape(-1, pred.shape[-1]), target.reshape(-1),
                                   reduction="none").reshape(target.shape)
        per_entries = 1
    else:
        per_step = (pred - target).pow(2).sum(-1)
        per_entries = pred.shape[-1]
    if mask is None:
        return per_step.mean() / per_entries
    w = mask.to(per_step.dtype)
    return (per_step * w).sum() / (w.sum().clamp_min(1.0) * per_entries)


def _check_pairs(z_anchor: torch.Tensor, z_positive: torch.Tensor, name: str) -> None:
    if z_anchor.dim() != 2 or z_anchor.shape != z_positive.shape:
        raise ValueError(f"{name}: z_anchor and z_positive must both be (B, d); got "
                         f"{tuple(z_anchor.shape)} and {tuple(z_positive.shape)}")
    if z_anchor.shape[0] < 2:
        raise ValueError(f"{name} needs at least 2 (anchor, positive) pairs, got {z_anchor.shape[0]}")


def sim_rcrl(z_anchor: torch.Tensor, z_positive: torch.Tensor, temperature: float = 0.1,
             similarity: str = "cosine", reduction: str = "mean") -> torch.Tensor:
    """L_SimRCRL, Eq. 4, for B (anchor, positive) pairs of one bucket each (z: (B, d)).

    ℓ_i = −log( e^{s(a_i,p_i)/τ} / Σ_{j≠i} [e^{s(a_i,a_j)/τ} + e^{s(a_i,p_j)/τ}] ).
    As written, the anchor's own positive is not in the denominator, so ℓ_i can be negative.
    s = dot product (Eq. 4) or cosine (the code's choice, default). ``sum`` is Eq. 4 as written.
    """
    _check_pairs(z_anchor, z_positive, "sim_rcrl")
    if similarity not in ("cosine", "dot"):
        raise ValueError(f"unknown similarity '{similarity}' (use 'cosine' or 'dot')")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"unknown reduction '{reduction}' (use 'mean' or 'sum')")
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    if similarity == "cosine":
        z_anchor, z_positive = F.normalize(z_anchor, dim=-1), F.normalize(z_positive, dim=-1)
    s_aa = z_anchor @ z_anchor.T / temperature
    s_ap = z_anchor @ z_positive.T / temperature
    off_diag = ~torch.eye(z_anchor.shape[0], dtype=torch.bool, device=z_anchor.device)
    neg_inf = torch.finfo(s_aa.dtype).min
    denom = torch.cat([s_aa.masked_fill(~off_diag, neg_inf), s_ap.masked_fill(~off_diag, neg_inf)], 1)
    loss = torch.logsumexp(denom, dim=1) - s_ap.diagonal()
    return loss.sum() if reduction == "sum" else loss.mean()


def ntxent(z: torch.Tensor, labels: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """pytorch-metric-learning's ``NTXentLoss`` as the reference code uses it (docs/fidelity.md item 2).

    Cosine similarity s. Every ordered pair (i, j), i ≠ j, y_i = y_j is a positive; the negatives
    of anchor i are all k with y_k ≠ y_i (other positives are not in the denominator);
    ℓ_ij = −log( e^{s_ij/τ} / (e^{s_ij/τ} + Σ_{k: y_k≠y_i} e^{s_ik/τ}) ), averaged over all
    positive pairs. No positive pairs: 0 (with a graph). PML's 1e-20 inside the log is omitted.
    """
    if z.dim() != 2 or labels.shape != (z.shape[0],):
        raise ValueError(f"ntxent: z must be (N, d) and labels (N,); got {tuple(z.shape)} and "
                         f"{tuple(labels.shape)}")
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    u = F.normalize(z, dim=-1)
    s = u @ u.T / temperature
    same = labels[:, None] == labels[None, :]
    positive = same & ~torch.eye(z.shape[0], dtype=torch.bool, device=z.device)
    # finite fill (not -inf): a row without negatives must not give NaN gradients
    neg_lse = torch.logsumexp(s.masked_fill(same, torch.finfo(s.dtype).min), dim=1, keepdim=True)
    per_pair = torch.logaddexp(s, neg_lse) - s  # (N, N), used where `positive`
    w = positive.to(s.dtype)
    return (per_pair * w).sum() / w.sum().clamp_min(1.0)


def rcrl(discriminator: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
         z_anchor: torch.Tensor, z_positive: torch.Tensor, z_negative: torch.Tensor) -> torch.Tensor:
    """L_RCRL, Eq. 2: (1/2B) Σ [(D(a, p) − 1)² + D(a, n)²], D(x, y) -> (B,) or (B, 1)."""
    _check_pairs(z_anchor, z_positive, "rcrl")
    if z_negative.shape != z_anchor.shape:
        raise ValueError(f"rcrl: z_negative {tuple(z_negative.shape)} must match z_anchor "
                         f"{tuple(z_anchor.shape)}")
    d_pos = discriminator(z_anchor, z_positive).reshape(-1)
    d_neg = discriminator(z_anchor, z_negative).reshape(-1)
    B = z_anchor.shape[0]
    if d_pos.shape[0] != B or d_neg.shape[0] != B:
        raise ValueError(f"rcrl: the discriminator must return one scalar per pair ({B}), "
                         f"got {d_pos.shape[0]}")
    return ((d_pos - 1).pow(2).sum() + d_neg.pow(2).sum()) / (2 * B)
