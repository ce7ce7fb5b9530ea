"""The speed paths of the train step are exact (or, for bf16, within seed noise): the cheap
dropout mask, the masked attention with dropout, the fused oneDNN linear, the dropped last
action token, and the bf16 loss curve against fp32 (bf16 counts as a speed-up only with this)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.models.fast.attention import attention_with_dropout
from condt.models.fast.dropout import drop_threshold, dropout, effective_p, keep_mask
from condt.models.fast.linear import fused_available, linear
from condt.models.transformer import GPT, GPTConfig, attention_mask
from condt.train import Trainer


# -- dropout ---------------------------------------------------------------------------------------
def test_keep_mask_drops_p_of_the_elements_uniformly():
    torch.manual_seed(0)
    k = keep_mask((1000, 1000), 0.1)
    assert k.dtype == torch.bool and k.shape == (1000, 1000)
    assert abs(1 - k.float().mean().item() - effective_p(0.1)) < 3e-3  # ~10 sigma of 1e6 draws
    # every 16-bit chunk position of a word is used alike (the top chunk is not biased)
    per_chunk = (~k).reshape(-1, 4).float().mean(0)
    assert torch.all((per_chunk - 0.1).abs() < 4e-3), per_chunk
    # columns and rows alike: no structure in the mask
    assert (~k).float().mean(0).std() < 0.02 and (~k).float().mean(1).std() < 0.02


def test_effective_p_is_within_2e_5_of_p_and_the_scale_keeps_the_expectation():
    for p in (0.05, 0.1, 0.25, 0.5):
        assert abs(effective_p(p) - p) < 2e-5
        assert -32768 <= drop_threshold(p) <= 32767
    torch.manual_seed(1)
    x = torch.ones(2000, 1000)
    y = dropout(x, 0.1)
    assert abs(y.mean().item() - 1.0) < 3e-3
    values = torch.unique(y).tolist()
    assert len(values) == 2 and values[0] == 0.0
    assert values[1] == pytest.approx(1 / (1 - effective_p(0.1)))


def test_dropout_is_reproducible_from_the_torch_seed_and_the_identity_in_eval():
    x = torch.randn(64, 60, 128)
    torch.manual_seed(3)
    a = dropout(x, 0.1)
    torch.manual_seed(3)
    b = dropout(x, 0.1)
    assert torch.equal(a, b) and not torch.equal(a, x)
    assert dropout(x, 0.1, training=False) is x
    assert dropout(x, 0.0) is x
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=1.0)


def test_dropout_gradient_is_the_same_mask():
    torch.manual_seed(4)
    x = torch.randn(32, 50, requires_grad=True)
    y = dropout(x, 0.3)
    y.sum().backward()
    kept = y.detach() != 0
    assert torch.allclose(x.grad[kept], torch.full_like(x.grad[kept], 1 / (1 - effective_p(0.3))))
    assert torch.all(x.grad[~kept] == 0)


# -- attention -------------------------------------------------------------------------------------
@pytest.mark.parametrize("heads", [1, 4])
@pytest.mark.parametrize("kind", ["causal", "bool", "additive", "queries"])
def test_attention_with_dropout_equals_sdpa_without_dropout(kind, heads):
    torch.manual_seed(5)
    B, T, hd = 3, 12, 8
    q, k, v = (torch.randn(B, heads, T, hd) for _ in range(3))
    pad = torch.ones(B, T, dtype=torch.bool)
    pad[0, :4] = False
    allowed = attention_mask(pad)  # (B, 1, T, T)
    if kind == "causal":
        mask, ref = None, F.scaled_dot_product_attention(q, k, v, is_causal=True)
    elif kind == "bool":
        mask, ref = allowed, F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
    elif kind == "additive":
        mask = torch.zeros(allowed.shape).masked_fill_(~allowed, -math.inf)
        ref = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
    else:  # the last layer's query rows only
        rows = slice(1, None, 3)
        q = q[:, :, rows]
        mask = allowed[..., rows, :]
        ref = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    out = attention_with_dropout(q, k, v, mask, 0.0)
    assert out.shape == ref.shape
    assert torch.allclose(out, ref, atol=1e-5)


def test_the_gpt_in_training_mode_uses_the_fast_paths_and_learns_the_same_function():
    """With dropout on, the fast and the torch paths draw different masks, so compare them with
    dropout's randomness averaged out: the same weights give the same expected output."""
    torch.manual_seed(6)
    cfg = GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=0.1)
    fast = GPT(cfg).train()
    slow = GPT(GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=0.1, fast=False)).train()
    slow.load_state_dict(fast.state_dict())
    x = torch.randn(2, 9, 32)
    pad = torch.ones(2, 9, dtype=torch.bool)
    pad[1, :3] = False
    with torch.no_grad():
        a = torch.stack([fast(x, pad) for _ in range(400)]).mean(0)
        b = torch.stack([slow(x, pad) for _ in range(400)]).mean(0)
        exact = fast.eval()(x, pad)
    real = pad.unsqueeze(-1).expand_as(a)
    assert (a - b)[real].abs().mean() < 0.05
    assert (a - exact)[real].abs().mean() < 0.1  # the mean of the noisy passes nears the eval pass


@pytest.mark.parametrize("mode", ["train", "eval"])
@pytest.mark.parametrize("activation", ["relu", "gelu"])
def test_the_fast_path_is_the_plain_gpt_without_dropout(mode, activation):
    """p = 0 (no masks to differ): `GPTConfig.fast` on CPU and the plain PyTorch GPT give the same
    outputs and gradients, with padding and the last layer's query rows, kernels built or not."""
    torch.manual_seed(15)
    kw = dict(n_embd=32, n_layer=2, n_head=2, dropout=0.0, activation=activation)
    fast = GPT(GPTConfig(**kw)).train(mode == "train")
    plain = GPT(GPTConfig(**kw, fast=False)).train(mode == "train")
    plain.load_state_dict(fast.state_dict())
    x = torch.randn(3, 9, 32, requires_grad=True)
    pad = torch.ones(3, 9, dtype=torch.bool)
    pad[2, :4] = False
    for mask, outputs in ((None, None), (pad, None), (pad, slice(1, None, 3))):
        results = []
        for model in (fast, plain):
            y = model(x, mask, outputs=outputs)
            results.append([y, *torch.autograd.grad(y.square().sum(), [x, *model.parameters()])])
        for a, b in zip(*results, strict=True):
            assert torch.allclose(a, b, atol=1e-5)


# -- fused linear ----------------------------------------------------------------------------------
@pytest.mark.skipif(not fused_available(torch.zeros(1)), reason="no oneDNN in this torch build")
@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("autocast", [False, True])
def test_fused_linear_matches_f_linear_forward_and_backward(relu, autocast):
    torch.manual_seed(7)
    x = torch.randn(5, 7, 16, requires_grad=True)
    w = torch.randn(24, 16, requires_grad=True)
    b = torch.randn(24, requires_grad=True)
    g = torch.randn(5, 7, 24)
    results = []
    for fused in (True, False):
        for p in (x, w, b):
            p.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            if fused:
                y = linear(x, w, b, relu=relu)
            else:
                y = F.linear(x, w, b)
                y = F.relu(y) if relu else y
        y.backward(g.to(y.dtype))
        results.append([y.float(), x.grad.clone(), w.grad.clone(), b.grad.clone()])
        assert x.grad.dtype == w.grad.dtype == torch.float32
    tol = 1e-2 if autocast else 1e-5
    for fused_t, ref_t in zip(*results, strict=True):
        assert torch.allclose(fused_t, ref_t, atol=tol, rtol=tol)


# -- the decision transformer -----------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["dt", "condt"])
def test_dropping_the_last_action_token_changes_no_prediction(variant):
    from condt.models.decision_transformer import DecisionTransformer
    from condt.presets import resolve

    cfg = resolve(RunConfig(variant=variant, dataset="hopper-medium")).model
    torch.manual_seed(8)
    model = DecisionTransformer(variant, cfg, (11,), 3, discrete=False).eval()
    B, K = 4, 20
    s, a = torch.randn(B, K, 11), torch.randn(B, K, 3).clamp(-1, 1)
    g, t = torch.rand(B, K), torch.randint(0, 900, (B, K))
    mask = torch.ones(B, K, dtype=torch.bool)
    mask[0, :5] = False
    pred = model(s, a, g, t, mask=mask)
    # the reference: the whole sequence through the full pass, then the state rows
    n, i = model.tokens_per_step, model._state_index
    z_s, z_a, z_g = model.embeddings(s, a, g)
    tokens = (z_g, z_s, z_a) if model.return_token else (z_s, z_a)
    x = torch.stack(tokens, 2) + model.embed_timestep(t).unsqueeze(2)
    x = model.embed_ln(x.reshape(B, K * n, -1))
    tm = mask.unsqueeze(-1).expand(B, K, n).reshape(B, K * n)
    ref = model.predict_action(model.transformer(x, tm)[:, i::n])
    assert torch.allclose(pred[mask], ref[mask], atol=1e-5)


# -- bf16 ------------------------------------------------------------------------------------------
def _curve(precision: str, seed: int, ds) -> np.ndarray:
    cfg = RunConfig(variant="dt", dataset="hopper-medium", seed=seed).with_overrides({
        "model.embed_dim": 64, "model.n_layer": 2, "model.context_length": 10,
        "train.batch_size": 32, "train.steps": 400, "train.warmup_steps": 40, "train.lr": 1e-3,
        "train.pretrain_steps": 0, "train.precision": precision, "eval.episodes": 0,
        "eval.export_embeddings": False})
    torch.manual_seed(seed)
    tr = Trainer(resolve_config(cfg, ds), ds)
    losses = [float(tr.step()["loss/dt"]) for _ in range(cfg.train.steps)]
    return np.asarray(losses).reshape(-1, 50).mean(1)  # 8 windows of 50 steps


def test_bf16_dt_loss_curve_matches_fp32_within_seed_noise(hopper_small):
    """Same seeds, data order and dropout masks; only the precision differs. At every window the
    bf16 mean curve is within one seed-to-seed standard deviation of the fp32 mean curve, and
    both fall."""
    seeds = (0, 1, 2)
    fp32 = np.stack([_curve("fp32", s, hopper_small) for s in seeds])
    bf16 = np.stack([_curve("bf16", s, hopper_small) for s in seeds])
    seed_sd = fp32.std(0, ddof=1)
    gap = np.abs(bf16.mean(0) - fp32.mean(0))
    assert np.all(gap <= seed_sd), f"gap {gap} vs seed sd {seed_sd}"
    assert fp32[:, -1].mean() < 0.7 * fp32[:, 0].mean() and bf16[:, -1].mean() < 0.7 * bf16[:, 0].mean()


@pytest.mark.parametrize("p", [0.0, 0.3])
def test_attention_backward_matches_autograd_of_the_same_graph(p):
    from condt.models.fast.attention import _Attention
    from condt.models.fast.dropout import scale_mask

    torch.manual_seed(9)
    N, Tq, T, hd = 3, 5, 7, 4
    q, k, v = (torch.randn(N, n, hd, dtype=torch.float64, requires_grad=True) for n in (Tq, T, T))
    mask = torch.zeros(N, Tq, T, dtype=torch.float64)
    mask[0, :, :2] = -math.inf
    g = torch.randn(N, Tq, hd, dtype=torch.float64)
    torch.manual_seed(10)
    y = _Attention.apply(q, k, v, mask, p, False)
    grads = torch.autograd.grad(y, (q, k, v), g)
    torch.manual_seed(10)  # the same dropout mask for the reference
    probs = (torch.baddbmm(mask, q, k.transpose(1, 2), alpha=1 / math.sqrt(hd))).softmax(-1)
    if p > 0:
        probs = probs * scale_mask(probs.shape, p, probs.dtype)
    ref = torch.bmm(probs, v)
    ref_grads = torch.autograd.grad(ref, (q, k, v), g)
    assert torch.allclose(y, ref)
    for a, b in zip(grads, ref_grads, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64])
def test_scale_mask_holds_zero_and_the_scale_in_the_dtype(dtype):
    from condt.models.fast.dropout import scale_mask

    torch.manual_seed(11)
    m = scale_mask((300, 200), 0.1, dtype)
    assert m.dtype == dtype
    values = torch.unique(m.float()).tolist()
    assert values[0] == 0.0 and values[1] == pytest.approx(1 / (1 - effective_p(0.1)), rel=1e-2)
    assert abs((m == 0).float().mean().item() - 0.1) < 0.01
