"""The fused CPU kernels (condt/models/fast/cpu_kernels.cpp) compute what the PyTorch ops they replace
compute: the dropout mask's rate and independence, ReLU's backward with the bias gradient, and
the residual add + dropout + LayerNorm joint with its backward, against float64 references that
use the very same mask. Plus: thread-count invariance, and the fallback when they are off."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

from condt.models import fast
from condt.models.fast import kernels
from condt.models.fast.attention import _Attention
from condt.models.fast.dropout import effective_p
from condt.models.transformer import GPT, GPTConfig

needs_kernels = pytest.mark.skipif(not kernels.available(), reason="the CPU kernels did not build")
DTYPES = [torch.float32, torch.bfloat16]


def test_the_kernels_build_where_there_is_a_compiler():
    if shutil.which("g++") is None and shutil.which("c++") is None:
        pytest.skip("no C++ compiler here: the PyTorch fallback is what runs")
    assert kernels.available(), "g++ is here but condt/models/fast/cpu_kernels.cpp did not build"


def _mask(shape, seed: int, p: float, dtype=torch.float32) -> torch.Tensor:
    """The kernel's scale mask itself: the kernel applied to ones."""
    return kernels.apply_mask(torch.ones(shape, dtype=dtype), seed, p)


def _threads(n: int, fn):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn()
    finally:
        torch.set_num_threads(old)


# -- dropout ---------------------------------------------------------------------------------------
@needs_kernels
@pytest.mark.parametrize("dtype", DTYPES)
def test_kernel_mask_has_the_rate_the_scale_and_no_structure(dtype):
    m = _mask((1000, 1000), seed=12345, p=0.1, dtype=dtype).float()
    values = torch.unique(m).tolist()
    assert values[0] == 0.0 and len(values) == 2
    assert values[1] == pytest.approx(1 / (1 - effective_p(0.1)), rel=4e-3)  # bf16 rounds the scale
    dropped = (m == 0).float()
    assert abs(dropped.mean().item() - effective_p(0.1)) < 3e-3  # ~10 sigma of 1e6 draws
    # no structure along rows, columns, or the index modulo small periods
    assert dropped.mean(0).std() < 0.02 and dropped.mean(1).std() < 0.02
    for period in (2, 4, 8, 16):
        per = dropped.reshape(-1, period).mean(0)
        assert torch.all((per - 0.1).abs() < 5e-3), (period, per)
    # neighbouring elements are independent: P(both dropped) = p^2
    flat = dropped.reshape(-1)
    assert abs((flat[1:] * flat[:-1]).mean().item() - 0.01) < 1e-3


@needs_kernels
def test_kernel_masks_of_different_seeds_are_uncorrelated_and_a_seed_repeats():
    a = (_mask((500, 400), 1, 0.5) == 0).float()
    b = (_mask((500, 400), 2, 0.5) == 0).float()
    assert torch.equal(a, (_mask((500, 400), 1, 0.5) == 0).float())
    corr = torch.corrcoef(torch.stack([a.reshape(-1), b.reshape(-1)]))[0, 1]
    assert abs(corr.item()) < 0.01


@needs_kernels
@pytest.mark.parametrize("dtype", DTYPES)
def test_kernel_dropout_is_x_times_its_mask_and_its_gradient_is_the_mask(dtype):
    x = torch.randn(37, 129).to(dtype)
    y = kernels.apply_mask(x, 99, 0.3)
    kept = _mask(x.shape, 99, 0.3) != 0
    scale = 1 / (1 - effective_p(0.3))  # in fp32, rounded once with the product
    assert torch.equal(y, torch.where(kept, x.float() * scale, 0.0).to(dtype))
    # the GPT's dropouts live in its residual joints: with no residual, x_new is dropout(x)
    xr = x.clone().requires_grad_()
    ln = torch.nn.LayerNorm(x.shape[-1])
    torch.manual_seed(5)
    out, _ = kernels.add_dropout_layer_norm(None, xr, ln, 0.3)
    torch.manual_seed(5)
    seed = kernels.draw_seed()
    assert torch.equal(out, kernels.apply_mask(x, seed, 0.3))
    out.backward(torch.ones_like(out))
    assert torch.equal(xr.grad, _mask(x.shape, seed, 0.3, dtype))


@needs_kernels
def test_kernel_dropout_follows_the_torch_seed():
    ln = torch.nn.LayerNorm(128)
    d = lambda x: kernels.add_dropout_layer_norm(None, x, ln, 0.1)[0]  # noqa: E731
    x = torch.randn(64, 59, 128)
    torch.manual_seed(3)
    a = d(x)
    torch.manual_seed(3)
    b = d(x)
    torch.manual_seed(4)
    c = d(x)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert abs((a == 0).float().mean().item() - 0.1) < 5e-3


@needs_kernels
def test_the_kernels_give_the_same_bits_on_one_thread_and_on_two():
    torch.manual_seed(6)
    x, y = torch.randn(64, 59, 128), torch.randn(64, 59, 128)
    g, h = torch.randn(64, 59, 512), torch.relu(torch.randn(64, 59, 512))
    ln = torch.nn.LayerNorm(128)

    def run():
        xr, yr = x.clone().requires_grad_(), y.clone().requires_grad_()
        ln.zero_grad()
        xn, hn = kernels.add_dropout_layer_norm(xr, yr, ln, 0.0)
        torch.autograd.backward([xn, hn], [x, y])
        return [kernels.apply_mask(x, 7, 0.1), *kernels.relu_grad_bias(g, h), xn, hn, xr.grad,
                yr.grad, ln.weight.grad.clone(), ln.bias.grad.clone()]

    for a, b in zip(_threads(1, run), _threads(2, run), strict=True):
        assert torch.equal(a, b)


# -- ReLU backward + bias gradient -----------------------------------------------------------------
@needs_kernels
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(64, 59, 512), (3, 7, 37), (1, 5)])
def test_relu_grad_bias_is_threshold_backward_and_its_column_sums(dtype, shape):
    torch.manual_seed(7)
    g = torch.randn(shape).to(dtype)
    y = torch.relu(torch.randn(shape)).to(dtype)
    gx, gb = kernels.relu_grad_bias(g, y)
    ref = torch.ops.aten.threshold_backward(g, y, 0)
    assert torch.equal(gx, ref)
    assert gb.dtype == torch.float32 and gb.shape == (shape[-1],)
    ref_sum = ref.double().reshape(-1, shape[-1]).sum(0)
    assert torch.allclose(gb.double(), ref_sum, atol=1e-4 * max(1, ref.shape[0]))


# -- residual add + dropout + LayerNorm -------------------------------------------------------------
def _reference(x, y, mask, ln):
    """float64: x_new = x + y * mask, h = LayerNorm(x_new)."""
    x_new = (0 if x is None else x) + y * mask
    return x_new, F.layer_norm(x_new, ln.normalized_shape, ln.weight.double(), ln.bias.double(), ln.eps)


@needs_kernels
@pytest.mark.parametrize("with_x", [True, False])
@pytest.mark.parametrize("p", [0.0, 0.2])
@pytest.mark.parametrize("D", [128, 40])
def test_add_dropout_layer_norm_matches_float64_with_the_same_mask(with_x, p, D):
    torch.manual_seed(8)
    ln = torch.nn.LayerNorm(D)
    with torch.no_grad():
        ln.weight.uniform_(0.5, 1.5)
        ln.bias.uniform_(-0.5, 0.5)
    x = torch.randn(5, 13, D, requires_grad=True) if with_x else None
    y = torch.randn(5, 13, D, requires_grad=True)
    g_xn, g_h = torch.randn(5, 13, D), torch.randn(5, 13, D)
    torch.manual_seed(9)
    xn, h = kernels.add_dropout_layer_norm(x, y, ln, p)
    torch.autograd.backward([xn, h], [g_xn, g_h])
    got = [y.grad, ln.weight.grad, ln.bias.grad] + ([x.grad] if with_x else [])

    torch.manual_seed(9)  # the same seed, hence the same mask
    mask = (_mask(y.shape, kernels.draw_seed(), p).double() if p > 0
            else torch.ones(y.shape, dtype=torch.float64))
    ln64 = torch.nn.LayerNorm(D).double()
    ln64.load_state_dict(ln.state_dict())
    x64 = None if x is None else x.detach().double().requires_grad_()
    y64 = y.detach().double().requires_grad_()
    rxn, rh = _reference(x64, y64, mask, ln64)
    torch.autograd.backward([rxn, rh], [g_xn.double(), g_h.double()])
    want = [y64.grad, ln64.weight.grad, ln64.bias.grad] + ([x64.grad] if with_x else [])
    assert torch.allclose(xn.double(), rxn, atol=1e-5)
    assert torch.allclose(h.double(), rh, atol=1e-4)
    for a, b in zip(got, want, strict=True):
        assert torch.allclose(a.double(), b, atol=1e-4, rtol=1e-4)


@needs_kernels
def test_add_dropout_layer_norm_in_bf16_is_the_fp32_result_rounded():
    torch.manual_seed(10)
    ln = torch.nn.LayerNorm(128)
    x, y = torch.randn(8, 11, 128), torch.randn(8, 11, 128)
    xb, yb = x.bfloat16(), y.bfloat16()
    torch.manual_seed(11)
    xn, h = kernels.add_dropout_layer_norm(xb, yb, ln, 0.1)
    assert xn.dtype == h.dtype == torch.bfloat16
    torch.manual_seed(11)
    rxn, rh = kernels.add_dropout_layer_norm(xb.float(), yb.float(), ln, 0.1)
    assert torch.allclose(xn.float(), rxn, atol=0.05, rtol=1e-2)
    assert torch.allclose(h.float(), rh, atol=0.05, rtol=2e-2)


@needs_kernels
@pytest.mark.parametrize("outputs", [None, slice(1, None, 3)])
def test_the_gpt_with_fused_joints_is_the_plain_stack_at_p_0(outputs):
    """Training mode, p = 0: every joint fused vs the plain PyTorch GPT (nn.LayerNorm and the
    adds), forward and grads."""
    torch.manual_seed(12)
    cfg = GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=0.0)
    fused = GPT(cfg).train()
    plain = GPT(GPTConfig(n_embd=32, n_layer=2, n_head=2, dropout=0.0, fast=False)).train()
    plain.load_state_dict(fused.state_dict())
    assert fast.fused_joints(fused, torch.zeros(1)) and not fast.fused_joints(plain, torch.zeros(1))
    assert fast.uses_cpu_kernels(fused, "cpu") and not fast.uses_cpu_kernels(plain, "cpu")
    x = torch.randn(4, 9, 32, requires_grad=True)
    pad = torch.ones(4, 9, dtype=torch.bool)
    pad[0, :3] = False
    results = []
    for model in (fused, plain):
        y = model(x, pad, outputs=outputs)
        g = torch.ones_like(y)
        results.append([y, *torch.autograd.grad(y, [x, *model.parameters()], g)])
    for a, b in zip(*results, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


# -- attention's dropout ---------------------------------------------------------------------------
@needs_kernels
def test_attention_with_the_kernel_mask_matches_autograd_of_the_same_graph():
    torch.manual_seed(13)
    N, Tq, T, hd = 3, 5, 7, 4
    q, k, v = (torch.randn(N, n, hd, requires_grad=True) for n in (Tq, T, T))
    mask = torch.zeros(N, Tq, T)
    mask[0, :, :2] = float("-inf")
    g = torch.randn(N, Tq, hd)
    torch.manual_seed(14)
    y = _Attention.apply(q, k, v, mask, 0.3, True)
    grads = torch.autograd.grad(y, (q, k, v), g)
    torch.manual_seed(14)
    drop = _mask((N, Tq, T), kernels.draw_seed(), 0.3)
    probs = torch.baddbmm(mask, q, k.transpose(1, 2), alpha=hd ** -0.5).softmax(-1)
    ref = torch.bmm(probs * drop, v)
    assert torch.allclose(y, ref, atol=1e-6)
    for a, b in zip(grads, torch.autograd.grad(ref, (q, k, v), g), strict=True):
        assert torch.allclose(a, b, atol=1e-5)


# -- off switch ------------------------------------------------------------------------------------
def test_with_the_kernels_off_training_runs_on_the_pytorch_path():
    code = ("import torch; from condt.models import fast; from condt.models.fast import kernels; "
            "from condt.models.transformer import GPT, GPTConfig; assert not kernels.available(); "
            "m = GPT(GPTConfig(32, 2, 2)).train(); x = torch.randn(2, 5, 32); "
            "assert not fast.fused_joints(m, x) and not fast.uses_cpu_kernels(m, 'cpu'); "
            "m(x).sum().backward(); print('ok')")
    env = {**os.environ, "CONDT_CPU_KERNELS": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_a_failed_build_warns_once_and_training_falls_back(tmp_path):
    """No compiler (CXX points nowhere, and an empty extension cache): one clear warning, and the
    PyTorch path trains."""
    code = ("import warnings, torch\nfrom condt.models.fast import kernels\n"
            "from condt.models.transformer import GPT, GPTConfig\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    assert not kernels.available() and not kernels.available()\n"
            "msgs = [str(x.message) for x in w if 'fused CPU kernels' in str(x.message)]\n"
            "assert len(msgs) == 1, msgs\nprint(msgs[0])\n"
            "m = GPT(GPTConfig(32, 2, 2)).train(); m(torch.randn(2, 5, 32)).sum().backward()\n")
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"),
           "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext")}
    env.pop("CONDT_CPU_KERNELS", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "did not build" in out.stdout and "Install g++" in out.stdout


def test_a_build_lock_left_by_a_killed_build_is_removed_and_a_live_one_is_waited_for(tmp_path):
    """torch's builder waits forever on its `lock` file: a killed build's lock would hang every
    later trial at its start; an empty .so (an interrupted link) would never be rebuilt."""
    import os
    import threading
    import time
    import warnings

    from condt.models.fast.kernels import clear_stale_build

    lock, so = tmp_path / "lock", tmp_path / "k.so"
    lock.touch()
    so.touch()
    old = time.time() - 1000
    os.utime(lock, (old, old))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        clear_stale_build(tmp_path, "k", stale_after_s=300)
    assert not lock.exists() and not so.exists()
    assert any("stale build lock" in str(w.message) for w in caught)

    lock.touch()  # a build in progress: waited for, then left to torch
    so.write_bytes(b"\x7fELF")
    threading.Timer(1.5, lock.unlink).start()
    t0 = time.monotonic()
    clear_stale_build(tmp_path, "k", stale_after_s=300)
    assert 1.0 < time.monotonic() - t0 < 10 and so.exists()


# -- compiler flags --------------------------------------------------------------------------------
def test_the_kernels_compile_for_the_cpu_they_run_on():
    avx2 = frozenset({"sse2", "avx", "avx2", "fma"})
    x86_512 = kernels.cflags("x86_64", avx2 | {"avx512f", "avx512bw"})
    assert "-march=native" in x86_512 and "-mprefer-vector-width=512" in x86_512
    x86_256 = kernels.cflags("x86_64", avx2)  # an AVX2-only CPU: no 512-bit preference
    assert "-march=native" in x86_256 and not any("vector-width" in f for f in x86_256)
    arm = kernels.cflags("aarch64", frozenset({"asimd", "bf16"}))
    assert "-mcpu=native" in arm and not any(f.startswith(("-march", "-mprefer")) for f in arm)
    other = kernels.cflags("riscv64", frozenset())
    assert "-O3" in other and not any(f.startswith(("-march", "-mcpu", "-mprefer")) for f in other)


@needs_kernels
def test_a_compiler_that_refuses_the_native_flags_gets_a_generic_build(monkeypatch):
    tried = []

    def build(_ext, flags):
        tried.append(flags)
        if flags != kernels._COMMON:
            raise RuntimeError("error: unknown value 'native' for -mcpu")

    monkeypatch.setattr(kernels, "_build", build)
    assert kernels._load.__wrapped__() is True  # the kernels of this process stay loaded
    assert tried == [kernels._CFLAGS, kernels._COMMON]


# -- inference attention ---------------------------------------------------------------------------
def _causal_reference(q, k, v, offset):
    """float64 softmax(q kᵀ/√d + causal) v, query i at position offset + i."""
    T = k.shape[-2]
    pos = torch.arange(q.shape[-2])[:, None] + offset
    allowed = torch.arange(T)[None, :] <= pos
    s = (q.double() @ k.double().transpose(-1, -2)) / q.shape[-1] ** 0.5
    return torch.softmax(s.masked_fill(~allowed, float("-inf")), -1) @ v.double()


@needs_kernels
@pytest.mark.parametrize("B, H, T, d", [(33, 1, 59, 128), (5, 2, 90, 64), (7, 3, 17, 40), (4, 1, 1, 16)])
def test_causal_attention_matches_float64_and_a_row_has_the_same_bits_in_any_call(B, H, T, d):
    """The kernel against float64 on strided q, k, v (split from one projection, as the model's);
    query rows computed in a call of their own (a window's last rows, the last alone) give the
    bits of the full call, on one thread and on two (each row on its own, in one fixed order)."""
    torch.manual_seed(T)
    qkv = torch.randn(B, T, 3 * H * d) * 2
    q, k, v = (t.view(B, T, H, d).transpose(1, 2) for t in qkv.split(H * d, dim=2))
    full = kernels.causal_attention(q, k, v, 0)
    ref = _causal_reference(q, k, v, 0)
    err = (full.double() - ref).abs().max().item()
    sdpa = (F.scaled_dot_product_attention(q, k, v, is_causal=True).double() - ref).abs().max().item()
    assert err < 2 * sdpa + 1e-6, (err, sdpa)  # as close as PyTorch's own fp32 attention
    tail = max(1, T // 3)
    for start in (T - tail, T - 1):
        part = kernels.causal_attention(q[:, :, start:], k, v, start)
        assert torch.equal(part, full[:, :, start:])
        # a shorter window (keys past the queries left out) gives the same rows too
        assert torch.equal(kernels.causal_attention(q[:, :, :start + 1], k[:, :, :start + 1],
                                                    v[:, :, :start + 1], 0), full[:, :, :start + 1])
    one = _threads(1, lambda: kernels.causal_attention(q, k, v, 0))
    two = _threads(2, lambda: kernels.causal_attention(q, k, v, 0))
    assert torch.equal(one, two) and torch.equal(one, full)


@needs_kernels
def test_causal_attention_refuses_queries_past_the_keys_and_other_dtypes():
    q = torch.randn(2, 1, 4, 8)
    with pytest.raises(RuntimeError, match="query positions past the keys"):
        kernels.causal_attention(q, q, q, 1)
    with pytest.raises(RuntimeError, match="float32 only"):
        kernels.causal_attention(q.double(), q.double(), q.double(), 0)


@needs_kernels
def test_the_inference_forward_takes_the_attention_kernel_and_matches_sdpa():
    """Grad off (evaluation, probes): the fast GPT's attention is the kernel, and its output is
    the plain GPT's (SDPA) to float rounding; in training it is not called."""
    torch.manual_seed(3)
    gpt = GPT(GPTConfig(n_embd=64, n_layer=2, n_head=2, dropout=0.0)).eval()
    x = torch.randn(6, 23, 64)
    calls = []
    real = kernels.causal_attention
    try:
        kernels.causal_attention = lambda *a: calls.append(1) or real(*a)
        with torch.no_grad():
            fast_out = gpt(x)
            last = gpt(x, last_only=True)
        assert len(calls) == 4
        gpt.train()
        gpt(x).sum().backward()
        assert len(calls) == 4
    finally:
        kernels.causal_attention = real
    plain = GPT(GPTConfig(n_embd=64, n_layer=2, n_head=2, dropout=0.0, fast=False))
    plain.load_state_dict(gpt.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fast_out, plain.eval()(x), atol=2e-5, rtol=0)
    assert torch.equal(last, fast_out[:, -1])


OTHER_BUILD = r"""
import json, sys, torch
from condt.models.fast import kernels
kernels._CFLAGS = [*kernels._COMMON, *json.loads(sys.argv[2])]
assert kernels.available()
sys.path.insert(0, sys.argv[1])
from test_kernels import _causal_reference
torch.manual_seed(0)
q, k, v = torch.randn(9, 40, 3 * 24).split(24, dim=2)
y = torch.ops.condt_cpu.causal_attention(q, k, v, 0)
err = (y.double() - _causal_reference(q, k, v, 0)).abs().max().item()
part = torch.ops.condt_cpu.causal_attention(q[:, 30:], k, v, 30)
print(err, torch.equal(part, y[:, 30:]))
"""


@pytest.mark.slow("compiles the kernels once more, with other flags (about 30 s)")
@needs_kernels
@pytest.mark.parametrize("extra", [[], ["-march=native", "-mno-avx512f"]], ids=["portable", "avx2"])
def test_another_build_of_the_attention_kernel_matches_float64_and_keeps_rows_apart(extra):
    """The portable loops (no -march) and, on x86, the 256-bit kernels that an AVX2-only CPU
    builds (here: this CPU's flags less AVX-512), beside the native build the other tests load."""
    if extra and platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the 256-bit kernels are x86's")
    out = subprocess.run([sys.executable, "-c", OTHER_BUILD, os.path.dirname(__file__), json.dumps(extra)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    err, same = out.stdout.split()[-2:]
    assert float(err) < 5e-6 and same == "True", out.stdout
