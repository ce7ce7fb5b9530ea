"""Input embeddings: states, actions, returns, timesteps, and DT+Rot's fixed rotations.

Layers outside the GPT keep PyTorch's default init, as in the reference code,
except the discrete action table, which the Atari code draws from N(0, 0.02).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

ReturnActivation = Literal["none", "tanh", "leaky_relu"]


def mlp_embedding(in_dim: int, hidden: int) -> nn.Sequential:
    """Reference-code encoder of the contrastive variants (docs/fidelity.md item 5):
    Linear → LReLU → Linear → LReLU."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(0.01),
                         nn.Linear(hidden, hidden), nn.LeakyReLU(0.01))


class NatureCNN(nn.Module):
    """Nature-DQN encoder for stacked frames: (..., C, H, W) in [0, 1] -> (..., hidden).

    Conv 8/4 32 → Conv 4/2 64 → Conv 3/1 64 (ReLU each) → Flatten (3136 for 84×84) → Linear → Tanh.
    uint8 frames are accepted and divided by 255, chunk by chunk: a batch of frames is never
    held as float32 at once, and neither is the first convolution's workspace.
    """

    def __init__(self, state_shape: tuple[int, ...], hidden: int) -> None:
        super().__init__()
        c, h, w = state_shape
        out_h, out_w = _conv_out(h), _conv_out(w)
        if out_h < 1 or out_w < 1:
            raise ValueError(f"frames {state_shape} are too small for the Nature CNN (need >= 36x36)")
        self.state_shape = tuple(state_shape)
        self.net = nn.Sequential(
            nn.Conv2d(c, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(64 * out_h * out_w, hidden), nn.Tanh(),
        )

    CHUNK = 512  # frames per pass: bounds the convolutions' workspace (Atari's B·K is 3,840+)
    # recompute the convolutions in backward from the uint8 frames instead of keeping their float
    # inputs and activations: Breakout's B = 128 step 2.9 -> 2.2 GB peak RSS, 2.2 -> 2.7 s here
    recompute = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[: x.dim() - 3]
        flat = x.reshape(-1, *self.state_shape)
        if self.recompute and torch.is_grad_enabled() and flat.dtype == torch.uint8:
            parts = [checkpoint(self._encode, part, use_reentrant=False) for part in flat.split(self.CHUNK)]
        else:
            parts = [self._encode(part) for part in flat.split(self.CHUNK)]
        y = torch.cat(parts)
        return y.reshape(*lead, y.shape[-1])

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.float() / 255.0 if x.dtype == torch.uint8 else x)


def _conv_out(n: int) -> int:
    n = (n - 8) // 4 + 1
    n = (n - 4) // 2 + 1
    return n - 2


class DiscreteActionEmbedding(nn.Module):
    """Atari action embedding: Embedding(n_actions, h) + Tanh, weights N(0, 0.02), as in the Atari DT code."""

    def __init__(self, n_actions: int, hidden: int) -> None:
        super().__init__()
        self.table = nn.Embedding(n_actions, hidden)
        nn.init.normal_(self.table.weight, mean=0.0, std=0.02)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.table(a))


class TimestepEmbedding(nn.Embedding):
    """τ_t: one learned vector per absolute timestep, clipped to max_ep_len − 1, as the gym DT code does."""

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return super().forward(t.clamp(0, self.num_embeddings - 1))


def state_embedding(state_shape: tuple[int, ...], hidden: int, kind: str) -> nn.Module:
    """Nature CNN for image states (C, H, W); Linear or 2-layer MLP for vector states."""
    if len(state_shape) == 3:
        return NatureCNN(state_shape, hidden)
    if len(state_shape) != 1:
        raise ValueError(f"state_shape must be (state_dim,) or (C, H, W), got {state_shape}")
    return _vector_embedding(state_shape[0], hidden, kind)


def action_embedding(act_dim: int, hidden: int, discrete: bool, kind: str) -> nn.Module:
    if discrete:
        return DiscreteActionEmbedding(act_dim, hidden)
    return _vector_embedding(act_dim, hidden, kind)


def _vector_embedding(in_dim: int, hidden: int, kind: str) -> nn.Module:
    if kind == "linear":
        return nn.Linear(in_dim, hidden)
    if kind == "mlp":
        return mlp_embedding(in_dim, hidden)
    raise ValueError(f"unknown embedding '{kind}' (use 'linear' or 'mlp')")


def return_embedding(hidden: int, activation: ReturnActivation) -> nn.Module:
    """(..., 1) -> (..., h). ``leaky_relu``: Alg. 1's non-linear embed_g (product variants);
    ``tanh``: Atari DT; ``none``: gym DT, as in the reference code."""
    acts: dict[str, nn.Module] = {"none": nn.Identity(), "tanh": nn.Tanh(),
                                  "leaky_relu": nn.LeakyReLU(0.01)}
    if activation not in acts:
        raise ValueError(f"unknown return activation '{activation}'")
    return nn.Sequential(nn.Linear(1, hidden), acts[activation])


class PairDiscriminator(nn.Module):
    """RCRL's D(x, y) -> scalar (paper Eq. 2): a small MLP on [x; y; x ⊙ y].

    The reference's Linear(2c → 1) on [x; y] is additive in x and y, so it cannot score whether
    two embeddings belong together; the product feature lets D measure their agreement.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(3 * dim, dim), nn.ReLU(), nn.Linear(dim, 1))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, y, x * y], dim=-1)).squeeze(-1)


# -- DT+Rot's fixed orthogonal matrices (paper §4; docs/fidelity.md item 7) ------------------


def haar_rotations(num: int, dim: int, generator: torch.Generator) -> torch.Tensor:
    """`num` Haar-distributed orthogonal (dim, dim) matrices: QR of a standard Gaussian with
    the columns' signs fixed by diag(R) (Mezzadri 2007). float64, (num, dim, dim)."""
    z = torch.randn(num, dim, dim, generator=generator, dtype=torch.float64)
    q, r = torch.linalg.qr(z)
    return q * torch.sgn(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)


def shifted_gaussian_rotations(loc: np.ndarray | torch.Tensor, std: float, dim: int,
                               generator: torch.Generator) -> torch.Tensor:
    """The reference code's sampler (docs/fidelity.md item 7): the Householder-product construction behind
    scipy's ``ortho_group``, with the Gaussian vectors drawn N(loc_b, std) instead of N(0, 1).

    H starts at I; for n = 0 … dim−1 draw x ∈ R^{dim−n}, set D = sign(x₀), x₀ += D‖x‖,
    v = x/‖x‖ and apply H[:, n:] ← −D · H[:, n:] (I − 2 v vᵀ). With loc = 0 this is Haar on O(dim);
    with loc ≠ 0 it is not (matrices of far-apart buckets become nearly equal). Batched over
    buckets; float64, (len(loc), dim, dim). det = ±1.
    """
    loc_t = torch.as_tensor(np.asarray(loc, dtype=np.float64)).reshape(-1)
    num = loc_t.shape[0]
    H = torch.eye(dim, dtype=torch.float64).repeat(num, 1, 1)
    for n in range(dim):
        x = torch.randn(num, dim - n, generator=generator, dtype=torch.float64) * std + loc_t[:, None]
        d = torch.where(x[:, 0] >= 0, 1.0, -1.0).to(torch.float64)
        x[:, 0] += d * x.norm(dim=1)
        v = x / x.norm(dim=1, keepdim=True)
        Hn = H[:, :, n:]
        Hn = Hn - 2.0 * (Hn @ v[:, :, None]) @ v[:, None, :]
        H[:, :, n:] = -d[:, None, None] * Hn
    return H
