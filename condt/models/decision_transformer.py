"""One Decision Transformer for the paper's five variants (paper §4-5, Alg. 1).

The variants differ only in how the return enters the tokens of step t (τ_t = timestep embedding):

=================  =================================================  ======================
variant            tokens of step t                                   contrastive (DTSA)
=================  =================================================  ======================
dt                 [e_g(g) + τ, e_s(s) + τ, e_a(a) + τ]               –
condt_wo_prod      same as dt                                         compress([e_s; e_a])
dt_prod            [e_s(s) ⊙ z_g + τ, e_a(a) ⊙ z_g + τ]               –
condt              same as dt_prod                                    compress([e_s⊙z_g; e_a⊙z_g])
dt_rot             [R_b e_s(s) + τ, R_b e_a(a) + τ]  (b = bucket(g))  –
                   (+ a leading e_g(g) + τ if rotation_keeps_return_token, Atari reference)
=================  =================================================  ======================

Then embed_ln → GPT → the action is predicted from the output at each step's state token.

Positions (``model.layout``): ``dt`` adds τ_t, one learned vector per absolute timestep, to every
token of step t and normalises the tokens (embed_ln), as the gym DT. ``mingpt`` is the Atari DT
of the original DT's code (docs/fidelity.md item 32): no τ_t and no embed_ln; instead every token gets a
learned vector for its position in the window plus one for the window's first timestep (both tables
zero-initialised), and the action head has no bias.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from condt.config import VARIANTS, ModelConfig, is_contrastive, uses_product, uses_rotation
from condt.models.embeddings import (
    PairDiscriminator,
    TimestepEmbedding,
    action_embedding,
    haar_rotations,
    return_embedding,
    shifted_gaussian_rotations,
    state_embedding,
)
from condt.models.transformer import GPT, GPTConfig

# as in the reference code: parameters whose module is one of these form the "input" group
INPUT_GROUP = ("embed_state", "embed_action", "embed_return", "compress", "discriminator")


def rotate_by_bucket(z: torch.Tensor, buckets: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """z (B, K, m, h) with each step's m vectors multiplied by R_b (b = buckets (B, K)), i.e.
    z @ rotations[buckets]ᵀ, without gathering a (B, K, h, h) matrix per step (about 1 GB, kept
    for backward, at Atari's B = 512, K = 30): steps are grouped by bucket, one product each.
    Off the CPU the grouping's sizes would be read back from the device every step, so there
    each step's matrix is gathered instead (`rotate_by_gathered_bucket`)."""
    if z.device.type != "cpu":
        return rotate_by_gathered_bucket(z, buckets, rotations)
    B, K, m, h = z.shape
    flat_b, flat_z = buckets.reshape(-1), z.reshape(B * K, m, h)
    order = torch.argsort(flat_b, stable=True)
    ids, counts = torch.unique_consecutive(flat_b[order], return_counts=True)
    parts = torch.split(flat_z[order], counts.tolist())
    rotated = torch.cat([part @ rotations[b].transpose(0, 1).to(part.dtype)
                         for part, b in zip(parts, ids.tolist(), strict=True)])
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel(), device=order.device)
    return rotated[inverse].reshape(B, K, m, h)


def rotate_by_gathered_bucket(z: torch.Tensor, buckets: torch.Tensor,
                              rotations: torch.Tensor) -> torch.Tensor:
    """`rotate_by_bucket` as one batched product with each step's R_b gathered: no value read
    back to the host, B·K·h² floats of memory (84 MB at gym's B 64, K 20, h 128)."""
    B, K, m, h = z.shape
    per_step = rotations[buckets.reshape(-1)].transpose(1, 2).to(z.dtype)
    return torch.bmm(z.reshape(B * K, m, h), per_step).reshape(B, K, m, h)


class DecisionTransformer(nn.Module):
    """DT / DT+Rot / DT+Prod / ConDT w/o Prod / ConDT, selected by `variant`.

    Args:
        variant: one of ``condt.config.VARIANTS``.
        cfg: a resolved ModelConfig (``condt.presets.resolve``).
        state_shape: ``(state_dim,)`` or ``(C, H, W)`` frames (Nature CNN).
        act_dim: action dimension, or the number of actions when `discrete`.
        discrete: logits head + Embedding action encoder (Atari).
        num_buckets: L return buckets (DT+Rot: one matrix per bucket).
        seed: seeds the rotation sampler (the parameters use torch's global RNG).
        rotation_loc: (num_buckets,) Gaussian means for ``cfg.rotation == "shifted_gaussian"``.
        rotation_std: its standard deviation (reference: gym 1, Atari 10).
    """

    def __init__(self, variant: str, cfg: ModelConfig, state_shape: tuple[int, ...], act_dim: int,
                 discrete: bool, num_buckets: int = 128, seed: int = 0,
                 rotation_loc: np.ndarray | None = None, rotation_std: float = 1.0) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant '{variant}'; choose one of {', '.join(VARIANTS)}")
        h = cfg.embed_dim
        self.variant = variant
        self.state_shape = tuple(int(d) for d in state_shape)
        self.act_dim = int(act_dim)
        self.discrete = bool(discrete)
        self.hidden = h
        self.max_ep_len = cfg.max_ep_len or 1000
        self.uses_product = uses_product(variant)
        self.uses_rotation = uses_rotation(variant)
        self.is_contrastive = is_contrastive(variant)
        # the product and the rotation encode g into z_s, z_a; Atari's reference DT+Rot keeps g too
        self.return_token = not self.uses_product and (
            not self.uses_rotation or bool(cfg.rotation_keeps_return_token))
        self.tokens_per_step = 3 if self.return_token else 2
        self._state_index = self.tokens_per_step - 2  # the state token of each step

        # Alg. 1 says linear embeddings; the reference code gives the contrastive variants
        # 2-layer MLPs (docs/fidelity.md item 5). Frames always use the CNN, discrete actions a table.
        kind = "mlp" if (cfg.embedding == "mlp" and self.is_contrastive) else "linear"
        self.embed_state = state_embedding(self.state_shape, h, kind)
        self.embed_action = action_embedding(self.act_dim, h, self.discrete, kind)
        # Alg. 1's embed_g is non-linear for the product; the DT return token is linear (gym) or
        # Linear+Tanh (Atari code); DT+Rot without a return token has no return embedding.
        self.embed_return: nn.Module | None = None
        if self.uses_product:
            self.embed_return = return_embedding(h, "leaky_relu")
        elif self.return_token:
            self.embed_return = return_embedding(h, "tanh" if self.discrete else "none")
        self.layout = cfg.layout or "dt"
        if self.layout == "dt":
            self.embed_timestep = TimestepEmbedding(self.max_ep_len, h)
            self.embed_ln = nn.LayerNorm(h)
        else:  # minGPT: a vector per token position and per window-start timestep, zeros at init
            self.pos_emb = nn.Parameter(torch.zeros(cfg.context_length * self.tokens_per_step, h))
            self.global_pos_emb = nn.Parameter(torch.zeros(self.max_ep_len, h))
        self.transformer = GPT(GPTConfig.from_model_config(cfg))
        head = nn.Linear(h, self.act_dim, bias=self.layout == "dt")
        self.predict_action = head if self.discrete else nn.Sequential(head, nn.Tanh())

        if self.is_contrastive:  # DTSA (Alg. 1) and RCRL's discriminator (Eq. 2)
            c = cfg.compress_dim or h
            self.compress = nn.Linear(2 * h, c)
            self.discriminator = PairDiscriminator(c)

        rotations = None
        if self.uses_rotation:
            gen = torch.Generator().manual_seed(int(seed))
            if (cfg.rotation or "haar") == "haar":
                rotations = haar_rotations(num_buckets, h, gen)
            else:
                if rotation_loc is None or np.shape(rotation_loc) != (num_buckets,):
                    raise ValueError("rotation='shifted_gaussian' needs rotation_loc of shape "
                                     f"({num_buckets},) (bucket midpoints), got "
                                     f"{None if rotation_loc is None else np.shape(rotation_loc)}")
                rotations = shifted_gaussian_rotations(rotation_loc, rotation_std, h, gen)
            rotations = rotations.float()
        # a buffer, so checkpoints carry the matrices
        # (the reference code loses them, docs/fidelity.md item 20)
        self.register_buffer("rotations", rotations)

    # -- Alg. 1 ---------------------------------------------------------------------------------
    def embed_states(self, states: torch.Tensor) -> torch.Tensor:
        """e_s(s) over any leading dims, (..., h): per state, so a rolling evaluation window can
        compute each state's once and pass the window's as `forward(state_embeddings=...)`."""
        return self.embed_state(states)

    def embeddings(self, states: torch.Tensor | None, actions: torch.Tensor,
                   returns_to_go: torch.Tensor, state_embeddings: torch.Tensor | None = None,
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Alg. 1 EMBEDDINGS over any leading dims: (z_s, z_a, z_g).

        Product variants: z_s = e_s(s) ⊙ z_g, z_a = e_a(a) ⊙ z_g. Others: plain e_s, e_a, and z_g
        is the return token's embedding (None for DT+Rot without a return token).
        `state_embeddings`: e_s(s) already computed (`embed_states`); `states` is then unused.
        """
        z_s = self.embed_state(states) if state_embeddings is None else state_embeddings
        z_a = self.embed_action(actions)
        z_g = None if self.embed_return is None else self.embed_return(returns_to_go.unsqueeze(-1))
        if self.uses_product:
            z_s, z_a = z_s * z_g, z_a * z_g
        return z_s, z_a, z_g

    def forward(self, states: torch.Tensor | None, actions: torch.Tensor, returns_to_go: torch.Tensor,
                timesteps: torch.Tensor, mask: torch.Tensor | None = None,
                buckets: torch.Tensor | None = None, last_only: bool = False,
                state_embeddings: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted actions (tanh) or logits at every step: (B, K, act_dim).

        states (B, K, *state_shape); actions (B, K, act_dim) float or (B, K) long; returns_to_go
        (B, K) already scaled; timesteps (B, K) long; mask (B, K) bool, False = left padding;
        buckets (B, K) long, required by DT+Rot. `last_only`: (B, act_dim) for step K−1 only.
        The prediction at step t never sees a_t (causal), so at inference a_t may be a placeholder.
        Pass mask=None when nothing is padded: attention then uses SDPA's causal fast path.
        `state_embeddings` (B, K, h): e_s(s) of the window, already computed (`embed_states`); the
        same result as from `states`, which may then be None.
        """
        x = self.input_tokens(states, actions, returns_to_go, timesteps, mask, buckets,
                              state_embeddings)
        B, n = x.shape[0], self.tokens_per_step
        K = x.shape[1] // n
        token_mask = None if mask is None else mask.unsqueeze(-1).expand(B, K, n).reshape(B, K * n)
        # no state token attends to the last action token (causal): drop it (exact)
        x = x[:, :-1]
        token_mask = None if token_mask is None else token_mask[:, :-1]
        if last_only:
            return self.predict_action(self.transformer(x, token_mask, last_only=True))
        # only the state tokens' outputs predict actions: the last layer computes just those
        out = self.transformer(x, token_mask, outputs=slice(self._state_index, None, n))
        return self.predict_action(out)

    def input_tokens(self, states: torch.Tensor | None, actions: torch.Tensor,
                     returns_to_go: torch.Tensor, timesteps: torch.Tensor,
                     mask: torch.Tensor | None = None, buckets: torch.Tensor | None = None,
                     state_embeddings: torch.Tensor | None = None,
                     before_positions: bool = False) -> torch.Tensor:
        """(B, K·n, h): the tokens the GPT sees, in the order (g,) s, a per step, after the
        positions and (layout ``dt``) embed_ln. Step t's state token is at
        ``t * tokens_per_step + state_token_index``. Inputs as in `forward`.
        `before_positions`: the same tokens before the positions (τ_t) and embed_ln, as the
        embeddings (and DT+Rot's rotation) make them: what the state probe reads as "pre"."""
        B, K = self._check_inputs(states, actions, returns_to_go, timesteps, mask, buckets,
                                  state_embeddings)
        if returns_to_go.dim() == 3:
            returns_to_go = returns_to_go.squeeze(-1)
        if mask is not None and self.discrete:
            actions = torch.where(mask, actions, 0)  # padded ids may be out of range
        z_s, z_a, z_g = self.embeddings(states, actions, returns_to_go, state_embeddings)
        if self.uses_rotation:  # T_g = R_b, applied before τ, as in the reference code
            if mask is not None:
                buckets = torch.where(mask, buckets, 0)
            z_s, z_a = rotate_by_bucket(torch.stack([z_s, z_a], dim=2), buckets,
                                        self.rotations).unbind(dim=2)
        tokens = (z_g, z_s, z_a) if self.return_token else (z_s, z_a)
        n = self.tokens_per_step
        x = torch.stack(tokens, dim=2)
        if before_positions:
            return x.reshape(B, K * n, self.hidden)
        if self.layout == "dt":
            x = x + self.embed_timestep(timesteps).unsqueeze(2)
            return self.embed_ln(x.reshape(B, K * n, self.hidden))
        return x.reshape(B, K * n, self.hidden) + self._mingpt_positions(timesteps, mask, n)

    # -- evaluation's caches (condt/evaluate.py) ---------------------------------------------------
    @property
    def tokens_are_per_step(self) -> bool:
        """Layout ``dt``: a step's tokens depend on that step alone (its inputs and its timestep's
        τ, no position in the window), so a rolling window can embed each step once
        (`step_tokens`) and run the GPT on the cached tokens (`act_from_tokens`)."""
        return self.layout == "dt"

    def step_tokens(self, states: torch.Tensor, actions: torch.Tensor, returns_to_go: torch.Tensor,
                    timesteps: torch.Tensor, buckets: torch.Tensor | None = None) -> torch.Tensor:
        """(B, tokens_per_step, h): the GPT's input tokens of one step per row, as `input_tokens`
        makes them inside a window (layout ``dt`` only). Inputs as in `forward` without the K
        dimension: states (B, *state_shape), actions (B, act_dim) or (B,), returns_to_go,
        timesteps (and buckets) (B,)."""
        if not self.tokens_are_per_step:
            raise ValueError(f"layout '{self.layout}' places tokens by their position in the window: "
                             "they cannot be embedded one step at a time")
        return self.input_tokens(states[:, None], actions[:, None], returns_to_go[:, None],
                                 timesteps[:, None], buckets=None if buckets is None else buckets[:, None])

    def first_qkv(self, tokens: torch.Tensor) -> torch.Tensor | None:
        """(..., 3h): the GPT's first-block projections of `tokens`, per token, or None where the
        first block is also the last (it then projects only the queried positions)."""
        if len(self.transformer.blocks) < 2:
            return None
        return self.transformer.first_qkv(tokens)

    def act_from_tokens(self, tokens: torch.Tensor, qkv: torch.Tensor | None = None) -> torch.Tensor:
        """`forward(..., last_only=True)` from the window's tokens (B, K·n, h) (`step_tokens` of
        each step, in order) and, optionally, their `first_qkv` (B, K·n, 3h): (B, act_dim)."""
        x = tokens[:, :-1]  # no state token attends to the last action token (causal)
        return self.predict_action(self.transformer(
            x, None, last_only=True, first_qkv=None if qkv is None else qkv[:, :-1]))

    @property
    def state_token_index(self) -> int:
        """Where a step's state token sits among its `tokens_per_step` (its action token follows)."""
        return self._state_index

    def _mingpt_positions(self, timesteps: torch.Tensor, mask: torch.Tensor | None,
                          n: int) -> torch.Tensor:
        """(B, K·n, h): each token's position in the window plus the window's first timestep.
        A left-padded window counts both from its first real step, as an unpadded one (the
        original code never pads; our evaluation's early windows are short, not padded)."""
        B, K = timesteps.shape
        if mask is None:
            local = self.pos_emb[: K * n].unsqueeze(0)
            start = timesteps[:, 0]
        else:
            pad = (~mask).sum(1).clamp(max=K - 1)  # left padding, in steps
            local = self.pos_emb[(torch.arange(K * n, device=mask.device) - n * pad[:, None]).clamp(min=0)]
            start = timesteps.gather(1, pad[:, None]).squeeze(1)
        glob = self.global_pos_emb[start.clamp(0, self.global_pos_emb.shape[0] - 1)]
        return local + glob.unsqueeze(1)

    def state_action_latent(self, states: torch.Tensor, actions: torch.Tensor,
                            returns_to_go: torch.Tensor) -> torch.Tensor:
        """z_sa for flat samples: states (N, *state_shape), actions (N, act_dim) or (N,) long,
        returns_to_go (N,) scaled.

        Contrastive variants: Alg. 1 DTSA, compress([z_s; z_a]) -> (N, compress_dim), without
        timestep embedding or LN. Other variants (only for the Fig. 4 t-SNE of DT): the plain
        concatenation [z_s; z_a] -> (N, 2h); DT+Prod includes the z_g product, DT+Rot has no
        rotation (the rotation needs a bucket, which is not an input here).
        """
        N = states.shape[0]
        if tuple(states.shape[1:]) != self.state_shape:
            raise ValueError(f"states must be (N, {', '.join(map(str, self.state_shape))}), "
                             f"got {tuple(states.shape)}")
        want_a = (N,) if self.discrete else (N, self.act_dim)
        if tuple(actions.shape) != want_a:
            raise ValueError(f"actions must be {want_a}, got {tuple(actions.shape)}")
        if returns_to_go.dim() == 2:
            returns_to_go = returns_to_go.squeeze(-1)
        z_s, z_a, _ = self.embeddings(states, actions, returns_to_go)
        z = torch.cat([z_s, z_a], dim=-1)
        return self.compress(z) if self.is_contrastive else z

    # -- parameter groups (docs/fidelity.md item 8) -----------------------------------------------
    def embedding_parameters(self) -> list[nn.Parameter]:
        """State/action/return embeddings, compress and discriminator (the pre-trained group)."""
        return [p for name, p in self.named_parameters() if name.split(".")[0] in INPUT_GROUP]

    def other_parameters(self) -> list[nn.Parameter]:
        """Positions (timestep embedding and embed_ln, or minGPT's tables), the GPT and the head."""
        return [p for name, p in self.named_parameters() if name.split(".")[0] not in INPUT_GROUP]

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    # -- checks -----------------------------------------------------------------------------------
    def _check_inputs(self, states: torch.Tensor | None, actions: torch.Tensor, rtg: torch.Tensor,
                      timesteps: torch.Tensor, mask: torch.Tensor | None,
                      buckets: torch.Tensor | None,
                      state_embeddings: torch.Tensor | None = None) -> tuple[int, int]:
        """Shape checks only (no host syncs). Returns (B, K)."""
        if state_embeddings is not None:
            if state_embeddings.dim() != 3 or state_embeddings.shape[2] != self.hidden:
                raise ValueError(f"state_embeddings must be (B, K, {self.hidden}) (`embed_states` "
                                 f"of the window's states), got {tuple(state_embeddings.shape)}")
            B, K = state_embeddings.shape[:2]
        elif states is None:
            raise ValueError("pass `states` (B, K, *state_shape) or their `state_embeddings`")
        elif states.dim() != 2 + len(self.state_shape) or tuple(states.shape[2:]) != self.state_shape:
            raise ValueError(f"states must be (B, K, {', '.join(map(str, self.state_shape))}), "
                             f"got {tuple(states.shape)}")
        else:
            B, K = states.shape[:2]
        want_a = (B, K) if self.discrete else (B, K, self.act_dim)
        if tuple(actions.shape) != want_a:
            kind = "long action ids" if self.discrete else "float actions"
            raise ValueError(f"actions must be {want_a} ({kind}), got {tuple(actions.shape)}")
        if tuple(rtg.shape) not in ((B, K), (B, K, 1)):
            raise ValueError(f"returns_to_go must be ({B}, {K}), got {tuple(rtg.shape)}")
        if tuple(timesteps.shape) != (B, K):
            raise ValueError(f"timesteps must be ({B}, {K}), got {tuple(timesteps.shape)}")
        if mask is not None and (tuple(mask.shape) != (B, K) or mask.dtype != torch.bool):
            raise ValueError(f"mask must be a ({B}, {K}) bool tensor (True = real step), got "
                             f"{tuple(mask.shape)} {mask.dtype}")
        if self.uses_rotation:
            if buckets is None:
                raise ValueError("dt_rot needs `buckets` (B, K) long: the return bucket of each step")
            if tuple(buckets.shape) != (B, K):
                raise ValueError(f"buckets must be ({B}, {K}), got {tuple(buckets.shape)}")
        return B, K
