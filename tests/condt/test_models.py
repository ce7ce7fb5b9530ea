"""DecisionTransformer: token layouts, rotations, causality, padding, last_only, groups, learning.

Models are the resolved presets shrunk to embed_dim 32 and one layer so the file runs in seconds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from condt.config import VARIANTS, RunConfig
from condt.losses import dt_loss
from condt.models import DecisionTransformer
from condt.models.transformer import attention_mask
from condt.presets import resolve

GYM_STATE, GYM_ACT, ATARI_STATE, ATARI_ACTIONS = (11,), 3, (4, 84, 84), 4
TOKENS = {"dt": 3, "condt_wo_prod": 3, "dt_prod": 2, "dt_rot": 2, "condt": 2}
BUCKETS = 16


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models: intra-op threads cost more than they save (10x on a 2-core VM)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_model(variant: str, dataset: str = "hopper-medium", fidelity: str = "paper",
               seed: int = 0, **update) -> DecisionTransformer:
    cfg = resolve(RunConfig(variant=variant, dataset=dataset, fidelity=fidelity)).model
    cfg = cfg.model_copy(update={"embed_dim": 32, "n_layer": 1, **update})
    atari = dataset == "breakout"
    torch.manual_seed(seed)
    return DecisionTransformer(
        variant, cfg, ATARI_STATE if atari else GYM_STATE, ATARI_ACTIONS if atari else GYM_ACT,
        discrete=atari, num_buckets=BUCKETS, seed=seed,
        rotation_loc=np.linspace(0.0, 3.6, BUCKETS), rotation_std=1.0)


def make_batch(model: DecisionTransformer, B: int = 3, K: int = 6, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    if model.discrete:
        actions = torch.randint(0, model.act_dim, (B, K), generator=g)
    else:
        actions = torch.rand(B, K, model.act_dim, generator=g) * 2 - 1
    return dict(states=torch.rand(B, K, *model.state_shape, generator=g), actions=actions,
                returns_to_go=torch.rand(B, K, generator=g) * 3,
                timesteps=torch.arange(K).repeat(B, 1) + 7,
                buckets=torch.randint(0, BUCKETS, (B, K), generator=g))


def sequence_length_fed_to_gpt(model: DecisionTransformer, batch: dict) -> int:
    seen: list[int] = []
    handle = model.transformer.register_forward_pre_hook(lambda mod, args: seen.append(args[0].shape[1]))
    with torch.no_grad():
        model(**batch)
    handle.remove()
    return seen[0]


# -- token layouts ------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("fidelity", ["paper", "reference"])
def test_gym_tokens_per_step_fed_to_transformer(variant, fidelity):
    model = make_model(variant, fidelity=fidelity)
    batch = make_batch(model, K=5)
    assert model.tokens_per_step == TOKENS[variant]
    # the last action token is dropped: no state token attends to it
    assert sequence_length_fed_to_gpt(model, batch) == 5 * TOKENS[variant] - 1


@pytest.mark.parametrize("fidelity,tokens", [("reference", 3), ("paper", 2)])
def test_atari_dt_rot_keeps_return_token_only_in_reference(fidelity, tokens):
    model = make_model("dt_rot", dataset="breakout", fidelity=fidelity)
    assert model.tokens_per_step == tokens
    assert sequence_length_fed_to_gpt(model, make_batch(model, B=1, K=2)) == 2 * tokens - 1


def test_product_tokens_multiply_state_and_action_embeddings_by_z_g():
    model = make_model("condt")
    b = make_batch(model)
    z_s, z_a, z_g = model.embeddings(b["states"], b["actions"], b["returns_to_go"])
    e_g = model.embed_return(b["returns_to_go"].unsqueeze(-1))
    assert torch.allclose(z_s, model.embed_state(b["states"]) * e_g)
    assert torch.allclose(z_a, model.embed_action(b["actions"]) * e_g)
    assert isinstance(model.embed_return[1], nn.LeakyReLU)


def test_reference_gives_mlp_embeddings_to_contrastive_variants_only():
    assert isinstance(make_model("condt", fidelity="reference").embed_state, nn.Sequential)
    assert isinstance(make_model("condt_wo_prod", fidelity="reference").embed_action, nn.Sequential)
    assert isinstance(make_model("dt_prod", fidelity="reference").embed_state, nn.Linear)
    assert isinstance(make_model("condt", fidelity="paper").embed_state, nn.Linear)


# -- rotations ------------------------------------------------------------------------------------


@pytest.mark.parametrize("fidelity", ["paper", "reference"])  # haar / shifted_gaussian
def test_rotations_orthogonal_distinct_buffered_and_seeded(fidelity):
    model = make_model("dt_rot", fidelity=fidelity, seed=3)
    R = model.rotations
    assert R.shape == (BUCKETS, 32, 32)
    eye = torch.eye(32).expand_as(R)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-5)
    assert (R[0] - R[1]).abs().max() > 0.1
    assert "rotations" in model.state_dict()
    assert torch.equal(make_model("dt_rot", fidelity=fidelity, seed=3).rotations, R)
    assert not torch.equal(make_model("dt_rot", fidelity=fidelity, seed=4).rotations, R)


def test_rotations_survive_a_state_dict_round_trip():
    src, dst = make_model("dt_rot", seed=1).eval(), make_model("dt_rot", seed=2).eval()
    dst.load_state_dict(src.state_dict())
    b = make_batch(src)
    assert torch.equal(dst.rotations, src.rotations)
    assert torch.allclose(dst(**b), src(**b))


def test_shifted_gaussian_far_from_origin_gives_near_identical_matrices():
    """docs/fidelity.md item 7: with loc >> std (Atari Qbert), the reference's 'Haar' matrices
    nearly coincide."""
    cfg = resolve(RunConfig(variant="dt_rot", dataset="qbert", fidelity="reference")).model
    model = DecisionTransformer("dt_rot", cfg.model_copy(update={"embed_dim": 16, "n_layer": 1}),
                                ATARI_STATE, 6, True, num_buckets=4, rotation_std=10.0,
                                rotation_loc=np.array([2000.0, 6000.0, 10000.0, 14000.0]))
    x = torch.nn.functional.normalize(torch.randn(100, 16), dim=1)
    cos = ((x @ model.rotations[0].T) * (x @ model.rotations[3].T)).sum(1).mean()
    assert cos > 0.9


def test_bucket_changes_dt_rot_prediction():
    model = make_model("dt_rot").eval()
    b = make_batch(model)
    other = dict(b, buckets=(b["buckets"] + 1) % BUCKETS)
    assert not torch.allclose(model(**b), model(**other))


def test_attention_mask_is_causal_hides_padding_and_never_masks_a_whole_row():
    """CPU SDPA returns 0 for a fully masked row, CUDA kernels can return NaN: keep the diagonal."""
    real = torch.tensor([[False, False, True, True], [False, False, False, False]])
    allowed = attention_mask(real)[:, 0]  # (B, T, T)
    T = real.shape[1]
    assert allowed.any(-1).all()
    assert allowed.diagonal(dim1=1, dim2=2).all()
    assert not (allowed & ~torch.ones(T, T, dtype=torch.bool).tril()).any()  # causal
    # real queries see exactly the real keys up to themselves
    assert allowed[0, 3].tolist() == [False, False, True, True]
    assert allowed[0, 2].tolist() == [False, False, True, False]


# -- inference semantics --------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("padded", [False, True])
def test_last_only_equals_last_position_of_full_forward(variant, padded):
    model = make_model(variant).eval()
    b = make_batch(model)
    if padded:
        mask = torch.ones(3, 6, dtype=torch.bool)
        mask[0, :4] = False
        b["mask"] = mask
    full = model(**b)
    last = model(**b, last_only=True)
    assert last.shape == (3, GYM_ACT)
    assert torch.allclose(last, full[:, -1], atol=1e-6)


@pytest.mark.parametrize("variant", VARIANTS)
def test_last_only_with_a_single_step_context(variant):
    model = make_model(variant).eval()
    b = make_batch(model, K=1)
    assert torch.allclose(model(**b, last_only=True), model(**b)[:, 0], atol=1e-6)


@pytest.mark.parametrize("variant", VARIANTS)
def test_prediction_at_t_ignores_a_t_and_later_inputs(variant):
    model = make_model(variant).eval()
    b = make_batch(model)
    t = 2
    changed = {k: v.clone() for k, v in b.items()}
    changed["actions"][:, t:] = torch.rand_like(changed["actions"][:, t:])
    changed["states"][:, t + 1:] += 1.0
    changed["returns_to_go"][:, t + 1:] += 1.0
    changed["timesteps"][:, t + 1:] += 3
    changed["buckets"][:, t + 1:] = (changed["buckets"][:, t + 1:] + 5) % BUCKETS
    with torch.no_grad():
        out, out2 = model(**b), model(**changed)
    assert torch.allclose(out[:, : t + 1], out2[:, : t + 1], atol=1e-6)
    assert not torch.allclose(out[:, t + 1:], out2[:, t + 1:])
    # and step t does depend on its state and its return (token, product or bucket)
    for key, delta in (("states", 1.0), ("returns_to_go", 1.0)):
        moved = {k: v.clone() for k, v in b.items()}
        moved[key][:, t] += delta
        if variant == "dt_rot":
            moved["buckets"][:, t] = (moved["buckets"][:, t] + 1) % BUCKETS
        assert not torch.allclose(model(**moved)[:, t], out[:, t])


@pytest.mark.parametrize("variant", VARIANTS)
def test_padded_steps_do_not_change_real_outputs(variant):
    model = make_model(variant).eval()
    b = make_batch(model)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[0, :2] = False
    mask[2, :] = False  # a fully padded row must stay finite
    b["mask"] = mask
    noisy = {k: v.clone() for k, v in b.items()}
    pad = ~mask
    noisy["states"][pad] = 5.0
    noisy["actions"][pad] = -10.0
    noisy["returns_to_go"][pad] = 0.0
    noisy["timesteps"][pad] = 0
    noisy["buckets"][pad] = 0
    with torch.no_grad():
        out, out2 = model(**b), model(**noisy)
    assert torch.isfinite(out).all() and torch.isfinite(out2).all()
    assert torch.allclose(out[mask], out2[mask], atol=1e-6)


@pytest.mark.parametrize("variant", VARIANTS)
def test_atari_cnn_discrete_forward(variant):
    model = make_model(variant, dataset="breakout", fidelity="reference")
    b = make_batch(model, B=2, K=3)
    b["mask"] = torch.tensor([[False, True, True], [True, True, True]])
    b["actions"][0, 0] = -1  # a padding id outside the action table must not crash
    logits = model(**b)
    assert logits.shape == (2, 3, ATARI_ACTIONS) and torch.isfinite(logits).all()
    assert torch.allclose(model.eval()(**b, last_only=True), model(**b)[:, -1], atol=1e-6)
    loss = dt_loss(logits, b["actions"], b["mask"], discrete=True)
    loss.backward()
    assert torch.isfinite(loss)
    z = model.state_action_latent(b["states"][1], b["actions"][1], b["returns_to_go"][1])
    assert z.shape == (3, model.compress.out_features if model.is_contrastive else 64)


# -- DTSA, groups, errors -------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_state_action_latent_and_discriminator(variant):
    model = make_model(variant)
    N = 7
    z = model.state_action_latent(torch.randn(N, *GYM_STATE), torch.rand(N, GYM_ACT), torch.rand(N))
    if model.is_contrastive:
        assert z.shape == (N, 50)  # Table 6: |s_a| = 50 for hopper-medium
        assert model.discriminator(z, z).shape == (N,)
    else:
        assert z.shape == (N, 64)
        assert not hasattr(model, "compress") and not hasattr(model, "discriminator")


@pytest.mark.parametrize("variant", VARIANTS)
def test_parameter_groups_partition_all_parameters(variant):
    model = make_model(variant)
    emb = {id(p) for p in model.embedding_parameters()}
    other = {id(p) for p in model.other_parameters()}
    assert emb and other and not emb & other
    assert emb | other == {id(p) for p in model.parameters()}
    assert {id(p) for p in model.embed_state.parameters()} <= emb
    assert {id(p) for p in model.embed_timestep.parameters()} <= other
    assert model.num_parameters() == sum(p.numel() for p in model.parameters())


def test_bad_inputs_raise_clear_errors():
    cfg = resolve(RunConfig(variant="dt", dataset="hopper-medium")).model
    with pytest.raises(ValueError, match="unknown variant"):
        DecisionTransformer("dt_plus", cfg, GYM_STATE, GYM_ACT, False)
    ref = resolve(RunConfig(variant="dt_rot", dataset="hopper-medium", fidelity="reference")).model
    with pytest.raises(ValueError, match="rotation_loc"):
        DecisionTransformer("dt_rot", ref, GYM_STATE, GYM_ACT, False)
    model = make_model("dt_rot")
    b = make_batch(model)
    with pytest.raises(ValueError, match="buckets"):
        model(**dict(b, buckets=None))
    with pytest.raises(ValueError, match="states"):
        model(**dict(b, states=b["states"][..., :5]))
    with pytest.raises(ValueError, match="actions"):
        model(**dict(b, actions=b["actions"][..., :1]))


# -- learning -------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", VARIANTS)
def test_few_optimizer_steps_reduce_dt_loss(variant):
    model = make_model(variant)
    b = make_batch(model, B=4, K=5)
    b["mask"] = torch.ones(4, 5, dtype=torch.bool)
    b["mask"][0, :2] = False
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def loss_now() -> torch.Tensor:
        return dt_loss(model(**b), b["actions"], b["mask"])

    model.eval()
    with torch.no_grad():
        before = loss_now().item()
    model.train()
    for _ in range(25):
        opt.zero_grad()
        loss_now().backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        after = loss_now().item()
    assert after < 0.5 * before


@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("stride,start", [(3, 1), (2, 0)])
def test_selected_outputs_equal_those_positions_of_the_full_pass(padded, stride, start):
    """Training reads only the state tokens: the last layer computing just those rows gives the
    same outputs as the full pass (with or without a padding mask)."""
    from condt.models.transformer import GPT, GPTConfig

    torch.manual_seed(0)
    gpt = GPT(GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=0.0)).eval()
    x = torch.randn(4, 6 * stride, 32)
    mask = None
    if padded:
        mask = torch.ones(4, 6 * stride, dtype=torch.bool)
        mask[0, : 2 * stride] = False
    full = gpt(x, mask)[:, start::stride]
    part = gpt(x, mask, outputs=slice(start, None, stride))
    assert part.shape == full.shape
    assert torch.allclose(part, full, atol=1e-6)


def test_dt_rot_rotates_each_step_by_its_buckets_matrix_without_gathering_one_per_step():
    import torch

    from condt.models.decision_transformer import rotate_by_bucket

    g = torch.Generator().manual_seed(0)
    B, K, h, L = 8, 5, 32, 16
    rotations = torch.linalg.qr(torch.randn(L, h, h, generator=g))[0]
    z = torch.randn(B, K, 2, h, generator=g, requires_grad=True)
    buckets = torch.randint(0, L, (B, K), generator=g)
    naive = z @ rotations[buckets].transpose(-1, -2)
    sizes = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: sizes.append(t.numel()) or t, lambda t: t):
        out = rotate_by_bucket(z, buckets, rotations)
    assert torch.allclose(out, naive, atol=1e-5)
    assert max(sizes) < B * K * h * h  # nothing of the (B, K, h, h) gather is kept for backward
    (grad,) = torch.autograd.grad(out.sum(), z)
    (want,) = torch.autograd.grad(naive.sum(), z)
    assert torch.allclose(grad, want, atol=1e-5)


def test_the_gathered_rotation_off_the_cpu_equals_the_grouped_one_and_reads_nothing_back():
    """`rotate_by_gathered_bucket` (what a GPU runs: no group sizes read back to the host) gives
    the grouped product's values and gradients."""
    import torch

    from condt.models.decision_transformer import rotate_by_bucket, rotate_by_gathered_bucket

    g = torch.Generator().manual_seed(1)
    B, K, h, L = 6, 4, 16, 8
    rotations = torch.linalg.qr(torch.randn(L, h, h, generator=g))[0]
    z = torch.randn(B, K, 2, h, generator=g, requires_grad=True)
    buckets = torch.randint(0, L, (B, K), generator=g)
    grouped = rotate_by_bucket(z, buckets, rotations)
    gathered = rotate_by_gathered_bucket(z, buckets, rotations)
    assert torch.allclose(gathered, grouped, atol=1e-5)
    (a,) = torch.autograd.grad(grouped.square().sum(), z)
    (b,) = torch.autograd.grad(gathered.square().sum(), z)
    assert torch.allclose(a, b, atol=1e-5)


def test_every_path_runs_the_one_block_stack_with_its_own_ops(monkeypatch):
    """Plain PyTorch, the CPU fast path, its fused training joints and evaluation's growing window
    all go through `transformer.stack`; what differs is the ops object it is given."""
    from condt.models import transformer
    from condt.models.fast import blocks, kernels

    seen: list[str] = []
    real = transformer.stack
    monkeypatch.setattr(transformer, "stack", lambda *a: seen.append(type(a[-1]).__name__) or real(*a))
    x = torch.randn(2, 9, 32)
    for fast in (False, True):
        torch.manual_seed(0)
        gpt = transformer.GPT(transformer.GPTConfig(n_embd=32, n_layer=2, n_head=2, fast=fast))
        gpt.train()(x)
        gpt.eval()(x)
    expected = ["Ops", "Ops", "FusedOps" if kernels.available() else "FastOps", "FastOps"]
    if blocks.extend_usable(gpt, x):
        with torch.no_grad():
            qkv = gpt.first_qkv(x)
            out, kv = blocks.extend(gpt, x[:, :1], qkv[:, :1], [torch.zeros(2, 0, 64)])
            assert torch.equal(out, gpt(x[:, :1], last_only=True, first_qkv=qkv[:, :1]))
            assert len(kv) == 1 and kv[0].shape == (2, 1, 64)
        expected += ["_GrowingWindow", "FastOps"]
    assert seen == expected
