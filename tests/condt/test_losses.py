"""Each loss against a direct, loop-based transcription of its equation on small hand-made tensors."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from condt.losses import dt_loss, ntxent, rcrl, sim_rcrl
from condt.models.embeddings import PairDiscriminator


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- Eq. 1 ----------------------------------------------------------------------------------------


def test_dt_loss_continuous_is_mse_over_non_padded_entries():
    g = _gen()
    pred, target = torch.randn(2, 4, 3, generator=g), torch.randn(2, 4, 3, generator=g)
    mask = torch.tensor([[False, True, True, True], [True, True, True, True]])
    total, count = 0.0, 0
    for b in range(2):
        for k in range(4):
            if mask[b, k]:
                for d in range(3):
                    total += (pred[b, k, d].item() - target[b, k, d].item()) ** 2
                    count += 1
    assert dt_loss(pred, target, mask).item() == pytest.approx(total / count, rel=1e-6)
    assert dt_loss(pred, target).item() == pytest.approx(F.mse_loss(pred, target).item(), rel=1e-6)


def test_dt_loss_discrete_is_cross_entropy_over_non_padded_steps():
    g = _gen(1)
    logits = torch.randn(2, 3, 4, generator=g)
    target = torch.tensor([[-100, 2, 3], [0, 1, 1]])  # padded entry holds an invalid id
    mask = torch.tensor([[False, True, True], [True, True, True]])
    terms = []
    for b in range(2):
        for k in range(3):
            if mask[b, k]:
                row = logits[b, k]
                log_z = math.log(sum(math.exp(v) for v in row.tolist()))
                terms.append(-(row[target[b, k]].item() - log_z))
    assert dt_loss(logits, target, mask, discrete=True).item() == pytest.approx(
        sum(terms) / len(terms), rel=1e-6)


def test_dt_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="differ"):
        dt_loss(torch.zeros(2, 3, 4), torch.zeros(2, 3, 5))
    with pytest.raises(ValueError, match="mask"):
        dt_loss(torch.zeros(2, 3, 4), torch.zeros(2, 3, 4), torch.ones(2, 4, dtype=torch.bool))


# -- Eq. 4 ----------------------------------------------------------------------------------------


def _sim(x: torch.Tensor, y: torch.Tensor, similarity: str) -> float:
    dot = sum(a * b for a, b in zip(x.tolist(), y.tolist(), strict=True))
    if similarity == "dot":
        return dot
    return dot / (math.sqrt(sum(a * a for a in x.tolist())) * math.sqrt(sum(b * b for b in y.tolist())))


def _sim_rcrl_loop(za, zp, tau, similarity, reduction):
    B = za.shape[0]
    losses = []
    for i in range(B):
        num = math.exp(_sim(za[i], zp[i], similarity) / tau)
        den = sum(math.exp(_sim(za[i], za[j], similarity) / tau)
                  + math.exp(_sim(za[i], zp[j], similarity) / tau) for j in range(B) if j != i)
        losses.append(-math.log(num / den))
    return sum(losses) if reduction == "sum" else sum(losses) / B


@pytest.mark.parametrize("similarity", ["dot", "cosine"])
@pytest.mark.parametrize("reduction", ["sum", "mean"])
@pytest.mark.parametrize("tau", [0.1, 0.7])
def test_sim_rcrl_matches_eq4_loop(similarity, reduction, tau):
    g = _gen(2)
    za, zp = 0.4 * torch.randn(5, 3, generator=g), 0.4 * torch.randn(5, 3, generator=g)
    got = sim_rcrl(za, zp, temperature=tau, similarity=similarity, reduction=reduction).item()
    assert got == pytest.approx(_sim_rcrl_loop(za, zp, tau, similarity, reduction), rel=1e-5, abs=1e-6)


def test_sim_rcrl_sum_is_batch_times_mean():
    g = _gen(3)
    za, zp = torch.randn(6, 4, generator=g), torch.randn(6, 4, generator=g)
    assert sim_rcrl(za, zp, reduction="sum").item() == pytest.approx(
        6 * sim_rcrl(za, zp, reduction="mean").item(), rel=1e-6)


def test_sim_rcrl_is_finite_for_huge_logits():
    g = _gen(4)
    za = (1e3 * torch.randn(8, 16, generator=g)).requires_grad_()
    zp = (1e3 * torch.randn(8, 16, generator=g)).requires_grad_()
    loss = sim_rcrl(za, zp, temperature=0.01, similarity="dot")  # logits ~ 1e9
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(za.grad).all() and torch.isfinite(zp.grad).all()


def test_sim_rcrl_rejects_bad_inputs():
    with pytest.raises(ValueError, match="same|both"):
        sim_rcrl(torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="at least 2"):
        sim_rcrl(torch.zeros(1, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="similarity"):
        sim_rcrl(torch.ones(3, 3), torch.ones(3, 3), similarity="l2")
    with pytest.raises(ValueError, match="reduction"):
        sim_rcrl(torch.ones(3, 3), torch.ones(3, 3), reduction="max")


# -- NT-Xent (reference code, docs/fidelity.md item 2) --------------------------------------------


def _ntxent_loop(z, labels, tau):
    n = z.shape[0]
    y = labels.tolist()
    losses = []
    for i in range(n):
        for j in range(n):
            if i == j or y[i] != y[j]:
                continue
            pos = math.exp(_sim(z[i], z[j], "cosine") / tau)
            neg = sum(math.exp(_sim(z[i], z[k], "cosine") / tau) for k in range(n) if y[k] != y[i])
            losses.append(-math.log(pos / (pos + neg)))
    return sum(losses) / len(losses)


@pytest.mark.parametrize("tau", [0.1, 0.5])
def test_ntxent_matches_per_pair_loop(tau):
    g = _gen(5)
    z = torch.randn(9, 4, generator=g)
    z[4] = z[3]  # a duplicated sample (same index drawn twice) still counts as a pair
    labels = torch.tensor([0, 0, 0, 1, 1, 1, 2, 2, 3])  # label 3 has no positive
    assert ntxent(z, labels, tau).item() == pytest.approx(_ntxent_loop(z, labels, tau), rel=1e-5)


def test_ntxent_without_positive_pairs_is_zero_with_grad():
    z = torch.randn(4, 3, generator=_gen(6), requires_grad=True)
    loss = ntxent(z, torch.arange(4))
    loss.backward()
    assert loss.item() == 0.0 and z.grad is not None and torch.isfinite(z.grad).all()


def test_ntxent_without_negatives_is_finite():
    z = torch.randn(4, 3, generator=_gen(7), requires_grad=True)
    loss = ntxent(z, torch.zeros(4, dtype=torch.long))
    loss.backward()
    assert loss.item() == pytest.approx(0.0, abs=1e-6) and torch.isfinite(z.grad).all()


def test_ntxent_is_finite_for_tiny_temperature():
    z = torch.randn(12, 8, generator=_gen(8), requires_grad=True)
    loss = ntxent(z, torch.arange(12) // 3, temperature=1e-4)  # logits up to 1e4
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(z.grad).all()


# -- Eq. 2 ----------------------------------------------------------------------------------------


def test_rcrl_matches_eq2_loop():
    g = _gen(9)
    za, zp, zn = (torch.randn(5, 3, generator=g) for _ in range(3))

    def disc(x, y):
        return (x * y).sum(-1)

    total = sum((_sim(za[i], zp[i], "dot") - 1) ** 2 + _sim(za[i], zn[i], "dot") ** 2 for i in range(5))
    assert rcrl(disc, za, zp, zn).item() == pytest.approx(total / 10, rel=1e-6)


def test_rcrl_discriminator_learns_to_separate_pairs():
    torch.manual_seed(0)
    centers = torch.randn(4, 8)
    bins = torch.randint(0, 4, (64,))
    other = (bins + torch.randint(1, 4, (64,))) % 4
    za = centers[bins] + 0.1 * torch.randn(64, 8)
    zp = centers[bins] + 0.1 * torch.randn(64, 8)
    zn = centers[other] + 0.1 * torch.randn(64, 8)
    disc = PairDiscriminator(8)
    opt = torch.optim.Adam(disc.parameters(), lr=1e-2)
    first = rcrl(disc, za, zp, zn).item()
    for _ in range(150):
        opt.zero_grad()
        loss = rcrl(disc, za, zp, zn)
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
