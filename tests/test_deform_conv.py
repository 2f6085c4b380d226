"""DCNv2 (sqs/model/deform_conv.py) against a per-location loop written from mmcv's kernel rules, in values and
gradients; mmcv's channel order; checkpointing; the recomputing torch path against plain autograd (gradcheck, what
it saves); the fused kernel's probe with fake torchvisions; float32 sampling positions under autocast; the fused
CUDA kernel where one runs."""

import math
import sys
import types

import pytest
import torch
import torch.utils.checkpoint

from sqs.model import deform_conv
from sqs.model.deform_conv import (DeformConv2dRecompute, ModulatedDeformConv2dPack, fused_op,
                                   modulated_deform_conv2d, sample_columns)  # fmt: skip


def bilinear_zero(img, y, x):
    """mmcv's dmcn_im2col_bilinear: 0 unless -1 < y < H and -1 < x < W; corners outside count as 0."""
    h, w = img.shape
    yf, xf = float(y), float(x)
    if not (-1 < yf < h and -1 < xf < w):
        return img.new_zeros(())
    y0, x0 = math.floor(yf), math.floor(xf)
    ly, lx = y - y0, x - x0
    total = img.new_zeros(())
    for yy, xx, wgt in ((y0, x0, (1 - ly) * (1 - lx)), (y0, x0 + 1, (1 - ly) * lx), (y0 + 1, x0, ly * (1 - lx)),
                        (y0 + 1, x0 + 1, ly * lx)):  # fmt: skip
        if 0 <= yy < h and 0 <= xx < w:
            total = total + img[yy, xx] * wgt
    return total


def loop_dcn(x, offset, mask, weight, bias, stride, padding, dilation, groups, deform_groups):
    """Output pixel by output pixel, kernel point by kernel point: the definition, slowly (tensors kept so that
    autograd gives the loop's gradients too)."""
    b, c_in, h, w = x.shape
    c_out, cpg, kh, kw = weight.shape
    ho, wo = offset.shape[-2:]
    k = kh * kw
    cpd = c_in // deform_groups
    out = []
    for n in range(b):
        rows = []
        for o in range(c_out):
            grp = o // (c_out // groups)
            plane = []
            for hh in range(ho):
                line = []
                for ww in range(wo):
                    acc = x.new_zeros(()) if bias is None else bias[o]
                    for ci in range(cpg):
                        c = grp * cpg + ci
                        g = c // cpd
                        for i in range(kh):
                            for j in range(kw):
                                p = i * kw + j
                                dy = offset[n, 2 * (g * k + p), hh, ww]
                                dx = offset[n, 2 * (g * k + p) + 1, hh, ww]
                                yy = hh * stride - padding + i * dilation + dy
                                xx = ww * stride - padding + j * dilation + dx
                                val = bilinear_zero(x[n, c], yy, xx)
                                acc = acc + weight[o, ci, i, j] * mask[n, g * k + p, hh, ww] * val
                    line.append(acc)
                plane.append(torch.stack(line))
            rows.append(torch.stack(plane))
        out.append(torch.stack(rows))
    return torch.stack(out)


@pytest.mark.parametrize("stride,padding,dilation,groups,deform_groups", [(1, 1, 1, 1, 1), (2, 1, 1, 1, 2),
                                                                          (1, 2, 2, 2, 1)])
def test_equals_the_loop_in_values_and_gradients(stride, padding, dilation, groups, deform_groups):
    torch.manual_seed(0)
    b, c_in, c_out, h, w, k = 1, 4, 2, 5, 6, 3
    ho = (h + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    wo = (w + 2 * padding - dilation * (k - 1) - 1) // stride + 1
    dt = torch.float64
    x = torch.randn(b, c_in, h, w, dtype=dt, requires_grad=True)
    # Offsets up to +-2.5 px: many points fall between pixels, some partly or wholly outside the map.
    offset = ((torch.rand(b, 2 * deform_groups * k * k, ho, wo, dtype=dt) - 0.5) * 5).requires_grad_()
    mask = torch.rand(b, deform_groups * k * k, ho, wo, dtype=dt, requires_grad=True)
    weight = torch.randn(c_out, c_in // groups, k, k, dtype=dt, requires_grad=True)
    bias = torch.randn(c_out, dtype=dt, requires_grad=True)
    args = (stride, padding, dilation, groups, deform_groups)
    ours = modulated_deform_conv2d(x, offset, mask, weight, bias, *args)
    ref = loop_dcn(x, offset, mask, weight, bias, *args)
    assert ours.shape == (b, c_out, ho, wo)
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)
    seed = torch.randn_like(ref)
    grads = torch.autograd.grad((ours * seed).sum(), (x, offset, mask, weight, bias))
    ref_grads = torch.autograd.grad((ref * seed).sum(), (x, offset, mask, weight, bias))
    for name, g, r in zip(("x", "offset", "mask", "weight", "bias"), grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-9, atol=1e-9, msg=f"d/d{name}")


def test_zero_offsets_and_unit_mask_is_the_plain_convolution():
    torch.manual_seed(1)
    x, weight = torch.randn(2, 3, 7, 9, dtype=torch.float64), torch.randn(5, 3, 3, 3, dtype=torch.float64)
    offset, mask = torch.zeros(2, 18, 4, 5, dtype=torch.float64), torch.ones(2, 9, 4, 5, dtype=torch.float64)
    ours = modulated_deform_conv2d(x, offset, mask, weight, None, stride=2, padding=1)
    torch.testing.assert_close(ours, torch.nn.functional.conv2d(x, weight, stride=2, padding=1))


def test_channel_order_is_mmcv_s():
    """Kernel point i's (dy, dx) are offset channels (2i, 2i+1), and the pack's conv_offset gives them as
    cat(o1, o2): a one-hot input shifted by a whole pixel along x only moves where the centre tap reads."""
    x = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    x[0, 0, 2, 3] = 1.0
    weight = torch.zeros(1, 1, 3, 3, dtype=torch.float64)
    weight[0, 0, 1, 1] = 1.0  # only the centre tap (point 4)
    offset = torch.zeros(1, 18, 5, 5, dtype=torch.float64)
    offset[:, 2 * 4 + 1] = 1.0  # dx of the centre point = +1 px
    out = modulated_deform_conv2d(x, offset, torch.ones(1, 9, 5, 5, dtype=torch.float64), weight, padding=1)
    assert out[0, 0, 2, 2] == 1.0 and out.sum() == 1.0  # pixel (2, 2) reads (2, 3)
    conv = ModulatedDeformConv2dPack(1, 1, 3, padding=1).double()
    with torch.no_grad():
        conv.weight.copy_(weight)
        conv.conv_offset.bias[2 * 4 + 1] = 1.0  # in o1 (channels 0..8): still the centre point's dx
        conv.conv_offset.bias[18:] = 30.0  # mask logits: sigmoid ~ 1
    with torch.no_grad():
        offset_pack, mask_pack = conv.offsets_and_mask(x)
        out_pack = conv(x)
    assert offset_pack[0, 9, 0, 0] == 1.0 and mask_pack.min() > 0.999
    assert float(out_pack[0, 0, 2, 2]) == pytest.approx(1.0, abs=1e-9)


def test_pack_state_dict_keys_and_initial_output():
    conv = ModulatedDeformConv2dPack(8, 8, 3, padding=1, deform_groups=2)
    assert list(conv.state_dict()) == ["weight", "conv_offset.weight", "conv_offset.bias"]
    assert conv.conv_offset.weight.shape == (2 * 27, 8, 3, 3)
    x = torch.randn(1, 8, 6, 6)
    # Zero conv_offset: no offsets, mask sigmoid(0) = 0.5.
    torch.testing.assert_close(conv(x), 0.5 * torch.nn.functional.conv2d(x, conv.weight, padding=1))


def test_works_under_gradient_checkpointing():
    torch.manual_seed(2)
    conv = ModulatedDeformConv2dPack(4, 4, 3, padding=1).double()
    with torch.no_grad():
        conv.conv_offset.weight.normal_(0, 0.3)
    x = torch.randn(1, 4, 6, 6, dtype=torch.float64, requires_grad=True)
    plain = conv(x).square().sum()
    g_plain = torch.autograd.grad(plain, (x, conv.conv_offset.weight))
    ckpt = torch.utils.checkpoint.checkpoint(conv, x, use_reentrant=False).square().sum()
    g_ckpt = torch.autograd.grad(ckpt, (x, conv.conv_offset.weight))
    torch.testing.assert_close(plain, ckpt)
    for a, b in zip(g_plain, g_ckpt):
        torch.testing.assert_close(a, b)


@pytest.mark.skipif(not torch.cuda.is_available() or fused_op() is None,
                    reason="needs CUDA and a torchvision whose deform_conv2d runs on it")  # fmt: skip
def test_fused_cuda_kernel_equals_the_torch_path_in_values_and_gradients():
    torch.manual_seed(3)
    leaves = [torch.randn(2, 8, 11, 13, device="cuda", dtype=torch.float64),
              (torch.rand(2, 2 * 2 * 9, 6, 7, device="cuda", dtype=torch.float64) - 0.5) * 6 + 0.123,
              torch.rand(2, 2 * 9, 6, 7, device="cuda", dtype=torch.float64),
              torch.randn(4, 8, 3, 3, device="cuda", dtype=torch.float64),
              torch.randn(4, device="cuda", dtype=torch.float64)]  # fmt: skip
    args = (2, 1, 1, 1, 2)
    seed = torch.randn(2, 4, 6, 7, device="cuda", dtype=torch.float64)
    results = {}
    for fused in (True, False):
        inputs = [t.clone().requires_grad_() for t in leaves]
        out = modulated_deform_conv2d(*inputs, *args, use_fused=fused)
        results[fused] = (out, torch.autograd.grad((out * seed).sum(), inputs))
    torch.testing.assert_close(results[True][0], results[False][0], rtol=1e-9, atol=1e-9)
    for name, a, b in zip(("x", "offset", "mask", "weight", "bias"), results[True][1], results[False][1]):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-7, msg=f"d/d{name}")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
def test_both_paths_under_cuda_autocast_stay_near_float32(dtype):
    """A ResNet-like DCN block under autocast: the fused op (where it runs) and the torch path within the
    half-precision product's error of the float32 result, gradients finite."""
    torch.manual_seed(5)
    conv = ModulatedDeformConv2dPack(64, 64, 3, padding=1).cuda()
    with torch.no_grad():
        conv.conv_offset.weight.normal_(0, 0.02)
    x = torch.randn(2, 64, 40, 72, device="cuda")
    reference = conv(x).detach()
    paths = [False] + ([True] if fused_op() is not None else [])
    for fused in paths:
        offset, mask = conv.offsets_and_mask(x)
        with torch.autocast("cuda", dtype=dtype):
            out = modulated_deform_conv2d(x, offset, mask, conv.weight, None, 1, 1, use_fused=fused)
        rel = (out.float() - reference).norm() / reference.norm()
        assert rel < (2e-3 if dtype == torch.float16 else 1.5e-2), (fused, rel.item())
        out.float().square().mean().backward()
        assert all(torch.isfinite(p.grad).all() for p in conv.parameters()), fused
        conv.zero_grad()


def _tiny(dt=torch.float64, seed=4, deform_groups=2):
    torch.manual_seed(seed)
    x = torch.randn(1, 4, 5, 6, dtype=dt, requires_grad=True)
    offset = ((torch.rand(1, 2 * deform_groups * 9, 3, 3, dtype=dt) - 0.5) * 5).requires_grad_()
    mask = torch.rand(1, deform_groups * 9, 3, 3, dtype=dt, requires_grad=True)
    weight = torch.randn(2, 4, 3, 3, dtype=dt, requires_grad=True)
    bias = torch.randn(2, dtype=dt, requires_grad=True)
    return (x, offset, mask, weight, bias), ((2, 2), (1, 1), (1, 1), 1, deform_groups)  # stride, padding, dilation


def test_the_recomputing_function_passes_gradcheck_and_equals_plain_autograd():
    inputs, args = _tiny()
    # Offsets shifted off the integer grid: bilinear sampling has kinks at whole pixels, where finite differences
    # and the analytic gradient disagree by construction.
    with torch.no_grad():
        inputs[1].add_(0.1234)
    assert torch.autograd.gradcheck(lambda *t: DeformConv2dRecompute.apply(*t, *args), inputs, eps=1e-6, atol=1e-5)
    seed = torch.randn(1, 2, 3, 3, dtype=torch.float64)
    recomputed = modulated_deform_conv2d(*inputs, *args, recompute=True)
    plain = modulated_deform_conv2d(*inputs, *args, recompute=False)
    assert recomputed.grad_fn.name().startswith("DeformConv2dRecompute")
    torch.testing.assert_close(recomputed, plain, rtol=0, atol=0)
    g_re = torch.autograd.grad((recomputed * seed).sum(), inputs)
    g_plain = torch.autograd.grad((plain * seed).sum(), inputs)
    for name, a, b in zip(("x", "offset", "mask", "weight", "bias"), g_re, g_plain):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12, msg=f"d/d{name}")


def _saved_numels(fn):
    numels = []

    def pack(t):
        numels.append(t.numel())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return numels


def test_the_torch_path_saves_x_offset_and_mask_not_the_columns():
    inputs, args = _tiny(dt=torch.float32, deform_groups=1)
    x, offset, mask, weight, _ = inputs
    columns = x.shape[1] * 9 * 3 * 3  # (B, C, K, Ho, Wo): what plain autograd keeps, twice
    recomputed = _saved_numels(lambda: modulated_deform_conv2d(*inputs, *args))
    plain = _saved_numels(lambda: modulated_deform_conv2d(*inputs, *args, recompute=False))
    assert sorted(recomputed) == sorted([x.numel(), offset.numel(), mask.numel(), weight.numel(), 2])
    assert sum(n >= columns for n in plain) >= 2  # the reference does keep them: the count can fail


def test_the_recomputation_follows_the_forward_s_autocast_state():
    conv = ModulatedDeformConv2dPack(4, 4, 3, padding=1)
    with torch.no_grad():
        conv.conv_offset.weight.normal_(0, 0.3)
    x = torch.randn(1, 4, 6, 6, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x)
    assert out.dtype == torch.bfloat16
    out.float().square().sum().backward()  # backward outside autocast recomputes the bf16 product
    assert x.grad.dtype == torch.float32 and torch.isfinite(x.grad).all()
    assert conv.weight.grad is not None and conv.conv_offset.weight.grad is not None


def test_sampling_positions_are_float32_under_autocast_for_half_inputs():
    """A one-hot map on a 1600-px row, read 0.25 px to the left of the hot pixel from column 1001: in bfloat16
    the positions near 1000 step by 4 px (and arange(1600) itself is not exact); in float32 the read is 0.25."""
    x = torch.zeros(1, 1, 1, 1600, dtype=torch.bfloat16)
    x[..., 1002] = 1.0
    offset = torch.zeros(1, 2, 1, 1600, dtype=torch.bfloat16)
    offset[:, 1] = 0.25  # dx of the only kernel point
    mask = torch.ones(1, 1, 1, 1600, dtype=torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        cols = sample_columns(x, offset, mask, (1, 1), (1, 1), (0, 0), (1, 1), 1)
    assert cols.dtype == torch.float32
    assert cols[0, 0, 0, 0, 1001].item() == 0.25 and cols[0, 0, 0, 0, 1002].item() == 0.75
    assert cols.sum().item() == 1.0


@pytest.fixture
def fake_torchvision(monkeypatch):
    """Install a fake `torchvision.ops` whose deform_conv2d is the given function; clears the probe's cache."""

    def install(op):
        package, ops = types.ModuleType("torchvision"), types.ModuleType("torchvision.ops")
        ops.deform_conv2d, package.ops = op, ops
        monkeypatch.setitem(sys.modules, "torchvision", package)
        monkeypatch.setitem(sys.modules, "torchvision.ops", ops)
        deform_conv._fused_op_on.cache_clear()

    yield install
    deform_conv._fused_op_on.cache_clear()


def _as_torch_path(x, offset, weight, bias, stride, padding, dilation, mask):
    return modulated_deform_conv2d(x, offset, mask, weight, bias, stride, padding, dilation, use_fused=False)


def test_a_fused_op_that_raises_on_the_device_is_not_used(fake_torchvision, caplog):
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise NotImplementedError("Could not run 'torchvision::deform_conv2d' with arguments from the 'CPU' backend")

    fake_torchvision(broken)
    with caplog.at_level("WARNING", logger="sqs.model.deform_conv"):
        assert fused_op("cpu") is None and fused_op("cpu") is None
    assert len(calls) == 1  # probed once per device and process
    assert "NotImplementedError" in caplog.text and "'CPU' backend" in caplog.text


def test_a_fused_op_that_runs_but_computes_something_else_is_not_used(fake_torchvision, caplog):
    fake_torchvision(lambda *args, **kwargs: 2 * _as_torch_path(*args, **kwargs))
    with caplog.at_level("WARNING", logger="sqs.model.deform_conv"):
        assert fused_op("cpu") is None
    assert "does not equal the plain convolution" in caplog.text


def test_a_fused_op_that_runs_correctly_is_used(fake_torchvision):
    fake_torchvision(_as_torch_path)
    assert fused_op("cpu") is _as_torch_path
    assert fused_op("cuda") is (None if not torch.cuda.is_available() else fused_op("cuda"))
