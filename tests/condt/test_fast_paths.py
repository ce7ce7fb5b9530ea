"""The speed paths of the train step are exact (or, for bf16, within seed noise): the cheap
dropout mask, the masked attention with dropout, the fused oneDNN linear, the dropped last
action token, and the bf16 loss curve against fp32 (bf16 counts as a speed-up only with this)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.models.fast import capability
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


def test_the_input_gradient_comes_from_onednn_by_default_only_on_amd_with_avx512():
    """MKL runs AVX2 code on AMD (Zen 4: oneDNN's g·W 1.05-1.10x the whole step); on an AVX2-only
    AMD (Zen 3) both libraries run AVX2 and MKL's was the faster, as it is on Intel."""
    by_default = capability.onednn_input_grad_by_default
    assert by_default("avx512_bf16", "AMD EPYC 9R14") and by_default("avx512", "AMD EPYC")
    assert not by_default("avx2", "AMD EPYC")  # Zen 3, or Zen 4 under ONEDNN_MAX_CPU_ISA=AVX2
    assert not by_default("avx512_amx", "Intel(R) Xeon(R) Platinum 8480+")
    assert not by_default("aarch64", "Neoverse-V1")


def _linear_grads_match_f_linear(relu: bool):
    """x, w, b (their .grad the fused linear's) and g: `linear`'s gradients against F.linear's (+ ReLU),
    to fp32 rounding."""
    x = torch.randn(64, 20, 128, requires_grad=True)
    w = torch.randn(512, 128, requires_grad=True)
    b = torch.randn(512, requires_grad=True)
    g = torch.randn(64, 20, 512)
    y = F.linear(x, w, b)
    (F.relu(y) if relu else y).backward(g)
    want = [t.grad.clone() for t in (x, w, b)]
    for t in (x, w, b):
        t.grad = None
    linear(x, w, b, relu=relu).backward(g)
    assert torch.allclose(x.grad, want[0], rtol=1e-5, atol=1e-4)
    assert torch.allclose(w.grad, want[1], rtol=1e-5, atol=1e-3)
    assert torch.allclose(b.grad, want[2], rtol=1e-5, atol=1e-4)
    return x, w, b, g


@pytest.mark.parametrize("choice", ["1", "0"])
def test_the_fp32_input_gradient_from_onednn_or_atens_matmul_is_g_times_w(monkeypatch, choice):
    """`capability.ONEDNN_INPUT_GRAD`: g·W from oneDNN's linear (the default on AMD with AVX-512) or
    ATen's matmul (elsewhere); either is F.linear's input gradient to fp32 rounding, and the weight's and
    bias's gradients do not change at all."""
    monkeypatch.setattr(capability, "ONEDNN_INPUT_GRAD", choice == "1")
    capability.reset()
    try:
        if not capability.probe().fused_linear["float32"]:
            pytest.skip("no oneDNN fp32 linear on this CPU")
        assert capability.probe().onednn_input_grad == (choice == "1")
        assert capability.probe().facts("fp32")["input_grad_kernel"] == (
            "onednn" if choice == "1" else "aten_mm")
        torch.manual_seed(5)
        x, w, b, g = _linear_grads_match_f_linear(relu=True)
        if choice == "0":  # ATen's matmul, exactly
            gx = (torch.relu(F.linear(x, w, b)) > 0) * g
            assert torch.equal(x.grad, (gx.reshape(-1, 512) @ w).view(x.shape))
    finally:
        capability.reset()


@pytest.mark.parametrize("choice", ["1", "0"])
def test_the_fp32_weight_gradient_from_onednn_or_atens_matmul_is_g_transposed_times_x(monkeypatch, choice):
    """`capability.ONEDNN_WEIGHT_GRAD`: gᵀ·x and the bias's gradient from oneDNN's backward-weights
    primitive (the default on AMD with AVX-512) or ATen's matmul and sum (elsewhere): F.linear's
    gradients to fp32 rounding, with the ReLU's fused bias gradient and without a ReLU."""
    monkeypatch.setattr(capability, "ONEDNN_WEIGHT_GRAD", choice == "1")
    capability.reset()
    try:
        cap = capability.probe()
        if not cap.fused_linear["float32"]:
            pytest.skip("no oneDNN fp32 linear on this CPU")
        if choice == "1" and not capability._try_weight_grad():
            pytest.skip("this torch's oneDNN has no backward-weights primitive")
        assert cap.onednn_weight_grad == (choice == "1")
        assert cap.facts("fp32")["weight_grad_kernel"] == ("onednn" if choice == "1" else "aten_mm")
        torch.manual_seed(6)
        for relu in (True, False):
            x, w, b, g = _linear_grads_match_f_linear(relu)
            if choice == "0":  # ATen's matmul, exactly
                y = F.linear(x, w, b).detach()
                gy = ((y > 0) * g if relu else g).reshape(-1, 512)
                assert torch.equal(w.grad, gy.t() @ x.detach().reshape(-1, 128))
    finally:
        capability.reset()


def _missing_bf16_linear() -> str:
    cap = capability.probe()
    return (f"this CPU ({cap.model}, {cap.isa}) has no oneDNN bf16 linear (on x86 it needs "
            f"AVX-512; {cap.why_not.get('bfloat16', '')}): bf16 takes the fp32 or the plain path, "
            "tested above")


@pytest.mark.skipif(not capability.probe().fused_linear["bfloat16"], reason=_missing_bf16_linear())
def test_bf16_runs_the_fused_onednn_linear_where_the_cpu_has_it():
    x = torch.randn(4, 16, dtype=torch.bfloat16, requires_grad=True)
    w = torch.randn(8, 16, requires_grad=True)
    y = linear(x, w, torch.zeros(8), relu=True)
    assert type(y.grad_fn).__name__ == "_FusedLinearBackward"
    assert capability.probe().facts("bf16")["linear_kernel"] == "onednn_fused"


def test_the_cpu_generation_comes_from_cpuinfo_where_it_says_one():
    """A virtual machine's model name ("AMD EPYC") hides the generation; x86's family and model
    (of the first processor) and Arm's implementer and part say it; nothing else gives ""."""
    x86 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
           "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 25\nmodel\t\t: 1\n")
    assert capability._generation(x86) == "family 26 model 2"
    arm = "processor\t: 0\nCPU implementer\t: 0x41\nCPU architecture: 8\nCPU part\t: 0xd0c\n"
    assert capability._generation(arm) == "implementer 0x41 part 0xd0c"
    assert capability._generation("processor\t: 0\nmodel name\t: Some CPU\n") == ""
    cap = capability.probe()
    assert cap.facts("fp32").get("cpu_generation", "") == cap.generation
    assert (f"({cap.generation})" in cap.describe()) == bool(cap.generation)


def test_the_capability_of_an_avx2_only_cpu_has_no_native_bf16_and_computes_bf16_in_fp32(monkeypatch):
    """The ISA class and bf16 support from an AVX2-only CPU's flags (an AMD EPYC 7763), and
    from this CPU's under oneDNN's cap; bf16 computes in fp32 where oneDNN's bf16 kernel is
    missing too (on this machine's oneDNN)."""
    flags = frozenset("fpu sse2 avx avx2 fma bmi2 sha_ni".split())
    assert capability._isa_class("x86_64", flags) == "avx2"
    assert capability._isa_class("x86_64", flags | {"avx512f", "avx512_bf16"}) == "avx512_bf16"
    assert capability._isa_class("x86_64", flags | {"avx512f", "avx512_bf16", "amx_bf16"}) == "avx512_amx"
    assert capability._isa_class("aarch64", frozenset({"asimd", "bf16"})) == "aarch64"
    assert capability._capped("avx512_amx", "AVX2") == "avx2"
    assert capability._capped("avx512_amx", "avx512_core_bf16") == "avx512_bf16"
    assert capability._capped("avx2", "AVX512_CORE_AMX") == "avx2"
    monkeypatch.setattr(capability, "_cpuinfo", lambda: ("AMD EPYC 7763 64-Core Processor", flags))
    monkeypatch.setattr(capability.platform, "machine", lambda: "x86_64")
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    capability.reset()
    try:
        cap = capability.probe()
        assert (cap.model, cap.isa, cap.bf16_native, cap.isa_flags) == (
            "AMD EPYC 7763 64-Core Processor", "avx2", False, ["avx2"])
        assert "AMD EPYC 7763" in cap.describe() and "native bf16 no" in cap.describe()
        assert cap.computes_bf16_in_fp32 == (not cap.fused_linear["bfloat16"] and cap.fused_linear["float32"])
        monkeypatch.setattr(capability, "FAST_BF16_LINEAR", False)  # PyTorch's own bf16 path, on request
        capability.reset()
        assert not capability.probe().computes_bf16_in_fp32
        monkeypatch.setattr(capability, "FAST_BF16_LINEAR", True)
        capability.reset()
        assert capability.probe() is capability.probe()  # probed once
    finally:
        capability.reset()


def test_the_override_forces_the_plain_bf16_path_with_one_line_on_stderr(monkeypatch, capfd):
    has_it = capability.probe().fused_linear["bfloat16"]  # without the override
    monkeypatch.setattr(capability, "FAST_BF16_LINEAR", False)
    capability.reset()
    try:
        torch.manual_seed(12)
        x = torch.randn(6, 16, requires_grad=True)
        w, b = torch.randn(8, 16, requires_grad=True), torch.randn(8, requires_grad=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ys = [linear(x, w, b, relu=True) for _ in range(3)]
            ref = F.relu(F.linear(x, w, b))
        assert type(ys[0].grad_fn).__name__ != "_FusedLinearBackward"
        assert ys[0].dtype == torch.bfloat16 and torch.equal(ys[0], ref)
        # the bf16 stream of the fast path (autocast off, fp32 parameters)
        y = linear(x.detach().bfloat16(), w, b)
        assert torch.equal(y, F.linear(x.detach().bfloat16(), w.bfloat16(), b.bfloat16()))
        y.float().sum().backward()
        assert w.grad.dtype == torch.float32 and b.grad.dtype == torch.float32
        err = capfd.readouterr().err
        assert err.count("bf16 runs the plain F.linear path") == 1, err
        # the reason: the override, or (a CPU without the kernel) the CPU
        assert (capability.BF16_LINEAR_OFF if has_it else "has no oneDNN bf16 linear") in err
        assert capability.probe().facts("bf16")["linear_kernel"] == "plain"
        assert capability.probe().facts("fp32")["linear_kernel"] == (
            "onednn_fused" if fused_available(x) else "plain")
    finally:
        monkeypatch.undo()
        capability.reset()


FALLBACK_SCRIPT = r"""
import importlib.util, json, sys
import numpy as np, torch, torch.nn.functional as F
spec = importlib.util.spec_from_file_location("small_datasets", sys.argv[1])
small = importlib.util.module_from_spec(spec); spec.loader.exec_module(small)
from condt.config import RunConfig
from condt.experiment import resolve_config
from condt.models.fast import capability
from condt.models.fast.linear import linear
from condt.models.transformer import GPT, GPTConfig
from condt.train import Trainer

if sys.argv[2:] == ["plain-bf16"]:  # the fused bf16 linear off (the test's override)
    capability.FAST_BF16_LINEAR = False
    capability.reset()
out = {"fused": capability.probe().fused_linear, "isa": capability.probe().isa}
torch.manual_seed(0)
x = torch.randn(3, 9, 32, requires_grad=True)
w, b = torch.randn(24, 32, requires_grad=True), torch.randn(24, requires_grad=True)
with torch.autocast("cpu", dtype=torch.bfloat16):
    y = linear(x, w, b, relu=True)
    out["linear_node"] = type(y.grad_fn).__name__
    out["linear_equal"] = bool(torch.equal(y, F.relu(F.linear(x, w, b))))
# a bf16 GEMM's arithmetic: bf16-rounded operands, products summed exactly (float64 here), one
# rounding of the result; forward and backward within one bf16 unit in the last place of it
gy = torch.randn(3, 9, 24).bfloat16()
grads = torch.autograd.grad(y, (x, w, b), gy)
x64, w64, b64 = (t.detach().bfloat16().double().requires_grad_() for t in (x, w, b))
ref = F.relu(F.linear(x64, w64, b64))
ref_grads = torch.autograd.grad(ref, (x64, w64, b64), gy.double())
def ulps(a, exact):
    return float(((a.double() - exact).abs() / (exact.abs() * 2 ** -7 + 1e-30)).max())
out["linear_ulps"] = max(ulps(a, e.detach()) for a, e in zip((y, *grads), (ref, *ref_grads)))
# the GPT through the fast path (bf16 stream) and the plain PyTorch GPT, both under autocast
kw = dict(n_embd=32, n_layer=2, n_head=2, dropout=0.0)
fast = GPT(GPTConfig(**kw)).train()
plain = GPT(GPTConfig(**kw, fast=False)).train()
plain.load_state_dict(fast.state_dict())
g = torch.randn(3, 9, 32)  # LayerNorm's output: the gradient of a random projection
res = []
for model in (fast, plain):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        o = model(x)
    res.append([o.detach().float(), *torch.autograd.grad((o.float() * g).sum(), [x, *model.parameters()])])
out["gpt_rel_err"] = max(float((a - c).norm() / c.norm()) for a, c in zip(*res))
ds = small.rollout_dataset(episodes=12, max_steps=150)
losses = {}
for precision in ("bf16", "fp32"):
    cfg = RunConfig(variant="dt", dataset="hopper-medium", seed=0).with_overrides({
        "model.embed_dim": 32, "model.n_layer": 2, "model.context_length": 10,
        "train.batch_size": 16, "train.steps": 20, "train.warmup_steps": 5, "train.lr": 1e-3,
        "train.pretrain_steps": 0, "train.precision": precision, "eval.episodes": 0,
        "eval.export_embeddings": False})
    tr = Trainer(resolve_config(cfg, ds), ds)
    losses[precision] = [float(tr.step()["loss/dt"]) for _ in range(20)]
    out[f"runtime_{precision}"] = tr.runtime
out["losses"] = losses
print("RESULT " + json.dumps(out))
"""


def test_without_the_bf16_linear_the_plain_path_runs_and_matches_f_linear(tmp_path):
    """A CPU without oneDNN's bf16 linear, made of this one: ``ONEDNN_MAX_CPU_ISA=AVX2`` on x86
    (oneDNN then behaves as on an AVX2-only CPU and has no bf16 inner product), the override
    elsewhere. The probe says so once; without native bf16 (x86 under the cap) the linears
    compute in fp32 on bf16-rounded operands, elsewhere they take the plain F.linear, and either
    keeps a bf16 GEMM's arithmetic; bf16 forward and backward of the GPT and a 20-step bf16
    train step run on it."""
    import json
    import os
    import platform
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ)
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    if x86:
        env["ONEDNN_MAX_CPU_ISA"] = "AVX2"
    small = Path(__file__).resolve().parents[1] / "small_datasets.py"
    r = subprocess.run([sys.executable, "-c", FALLBACK_SCRIPT, str(small), *([] if x86 else ["plain-bf16"])],
                       env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.split("RESULT ", 1)[1])
    assert out["fused"]["bfloat16"] is False and out["fused"]["float32"] is True
    assert r.stderr.count("condt: ") == 1, r.stderr[-2000:]  # one notice
    assert out["linear_ulps"] <= 1.0, out["linear_ulps"]  # a bf16 GEMM's arithmetic, either path
    if x86:  # no native bf16 under the cap: the products run as fp32 GEMMs
        assert out["isa"] == "avx2" and "has no oneDNN bf16 linear" in r.stderr
        assert "bf16 takes its products as fp32 GEMMs" in r.stderr
        assert out["linear_node"] == "_Fp32ComputedLinearBackward"
        assert out["runtime_bf16"]["linear_kernel"] == "fp32_compute"
    else:  # native bf16 with the fused kernel switched off: the plain F.linear
        assert "bf16 runs the plain F.linear path" in r.stderr
        assert out["linear_node"] != "_FusedLinearBackward" and out["linear_equal"]
        assert out["runtime_bf16"]["linear_kernel"] == "plain"
    assert out["gpt_rel_err"] < 0.1, out["gpt_rel_err"]  # the bf16 stream against autocast's fp32 one
    assert out["runtime_fp32"]["linear_kernel"] == "onednn_fused"
    assert out["runtime_bf16"]["bf16_native"] is False or not x86
    bf16, fp32 = (np.asarray(out["losses"][p]) for p in ("bf16", "fp32"))
    assert np.all(np.isfinite(bf16)) and bf16[-5:].mean() < bf16[:5].mean()
    assert np.abs(bf16 - fp32).max() < 0.01 * fp32.max(), (bf16, fp32)  # same seeds, same data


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


@pytest.mark.slow(reason="trains 6 x 400 steps (about 40 s on 2 cores)")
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


# -- the import arrow ------------------------------------------------------------------------------
def test_the_plain_gpt_imports_no_fast_path_and_the_fast_path_installs_itself_on_import():
    """One-way: condt/models/fast/ imports the plain model; transformer.py never imports back."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    from condt.models import transformer

    tree = ast.parse(Path(transformer.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    imported |= {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
    assert not {m for m in imported if m.startswith("condt.models")}, imported
    # importing the plain model alone (its package runs first) installs the CPU fast path
    code = ("import condt.models.transformer as t, condt.models.fast as f; "
            "assert t._cpu_forward is f.forward, t._cpu_forward")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


@pytest.mark.parametrize("fast", [True, False])
def test_the_first_blocks_projections_passed_in_give_the_same_output_bit_for_bit(fast):
    """Evaluation's cache of the first block's q, k, v (`GPT.first_qkv`): per token, so computed
    on other rows (here: one token at a time, padded to 32 rows) they give the same forward."""
    torch.manual_seed(0)
    gpt = GPT(GPTConfig(n_embd=32, n_layer=2, n_head=2, fast=fast)).eval()
    x = torch.randn(40, 11, 32)
    with torch.inference_mode():
        want = gpt(x, last_only=True)
        qkv = torch.stack([gpt.first_qkv(x[:32, i]) for i in range(11)], dim=1)
        qkv = torch.cat([qkv, torch.stack([gpt.first_qkv(x[8:, i])[24:] for i in range(11)], dim=1)])
        assert qkv.shape == (40, 11, 96)
        assert torch.equal(gpt(x, last_only=True, first_qkv=qkv), want)
        assert not torch.equal(gpt(x, last_only=True, first_qkv=qkv.roll(1, dims=0)), want)
    one = GPT(GPTConfig(n_embd=32, n_layer=1, n_head=2, fast=fast)).eval()
    with pytest.raises(ValueError, match="at least 2 blocks"):
        one(x, last_only=True, first_qkv=qkv)


def test_probing_the_cpu_leaves_the_seeded_generator_alone():
    """The probe runs on a process's first run: had it drawn from torch's default generator,
    the same seed would train another model when it is not the first (it did, by 5e-3 in the
    parameters' sum)."""
    capability.reset()
    try:
        torch.manual_seed(3)
        before = torch.get_rng_state()
        capability.probe()
        assert torch.equal(torch.get_rng_state(), before)
    finally:
        capability.reset()


@pytest.mark.parametrize("layers", [1, 2])
def test_a_row_of_an_inference_forward_has_the_same_bits_wherever_it_sits_in_the_batch(layers):
    """Batched evaluation against one episode at a time (padded to 32 rows): each row goes to
    whichever of the 2 threads its place gives it. SDPA's CPU kernel gave the one-row query of
    the last layer other bits on the second thread (AMD EPYC); inference takes baddbmm +
    softmax + bmm instead."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        gpt = GPT(GPTConfig(n_embd=32, n_layer=layers, n_head=1)).eval()
        x = torch.randn(40, 11, 32)
        with torch.inference_mode():
            batched = gpt(x, last_only=True)
            for r in range(40):
                alone = gpt(x[r:r + 1].expand(32, -1, -1).contiguous(), last_only=True)[0]
                assert torch.equal(batched[r], alone), f"row {r} of 40"
    finally:
        torch.set_num_threads(threads)


def test_python_m_condt_models_fast_prints_this_cpus_capability_without_a_warning():
    out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "condt.models.fast"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("CPU ") and "oneDNN linear: float32" in out.stdout
    assert "RuntimeWarning" not in out.stderr
