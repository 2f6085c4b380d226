"""DCNv2 (sqs/model/deform_conv.py) against a per-location loop written from mmcv's kernel rules, in values and
gradients; mmcv's channel order; checkpointing; the fused CUDA kernel where one imports."""

import math

import pytest
import torch
import torch.utils.checkpoint

from sqs.model.deform_conv import ModulatedDeformConv2dPack, fused_op, modulated_deform_conv2d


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
                    reason="needs CUDA and an importable torchvision")  # fmt: skip
def test_fused_cuda_kernel_equals_the_torch_path():
    torch.manual_seed(3)
    x = torch.randn(2, 8, 11, 13, device="cuda", dtype=torch.float64)
    offset = (torch.rand(2, 2 * 2 * 9, 6, 7, device="cuda", dtype=torch.float64) - 0.5) * 6
    mask = torch.rand(2, 2 * 9, 6, 7, device="cuda", dtype=torch.float64)
    weight = torch.randn(4, 8, 3, 3, device="cuda", dtype=torch.float64)
    bias = torch.randn(4, device="cuda", dtype=torch.float64)
    args = (2, 1, 1, 1, 2)
    fused = modulated_deform_conv2d(x, offset, mask, weight, bias, *args, use_fused=True)
    torch_path = modulated_deform_conv2d(x, offset, mask, weight, bias, *args, use_fused=False)
    torch.testing.assert_close(fused, torch_path, rtol=1e-9, atol=1e-9)
