"""Mixed precision: under CPU autocast (bfloat16 and float16) geometry and the custom kernels stay full precision.

CPU autocast has both dtypes in torch >= 2.1; CUDA autocast differs in what it promotes (CPU autocast itself
runs `linalg.inv` in float32, CUDA's does not), so the tests check the dtypes that reach the geometry, not only
that nothing raised. Tolerances against a float32 run without autocast:
- full-precision regions (renderer, occupancy splatting, kNN, camera projection): equal up to float32
  rounding (rtol 1e-5), gradients included;
- the sparse convolution (half-precision products, float32 sum): max error <= 2e-2 (bf16) / 3e-3 (fp16) of
  the output's largest magnitude; the deformable attention (half-precision linear layers around full-precision
  sampling locations): <= 1e-2 (bf16) / 2e-3 (fp16).
"""

import math

import pytest
import torch

from sqs.model.deformable import DeformableAggregation, key_points, lidar_to_image, project
from sqs.model.gaussian_to_voxel import splat_semantics
from sqs.model.gaussians import Gaussians
from sqs.model.interaction import knn
from sqs.model.splat import render
from sqs.model.sparse_conv import SubMConv3d

HALF = [torch.bfloat16, torch.float16]
CONV_TOLERANCE = {torch.bfloat16: 2e-2, torch.float16: 3e-3}
ATTENTION_TOLERANCE = {torch.bfloat16: 1e-2, torch.float16: 2e-3}


def run(fn, inputs: dict, dtype, backward_in_autocast: bool = False):
    """fn(**leaves) and the leaves' gradients of a fixed weighted sum of its outputs, under autocast `dtype`
    (None: off). The backward runs after the autocast region, as torch recommends, or inside it
    (`backward_in_autocast`), which the custom autograd functions must survive as well."""
    leaves = {k: v.detach().clone().requires_grad_(v.is_floating_point()) for k, v in inputs.items()}
    with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        outs = fn(**leaves)
        outs = outs if isinstance(outs, tuple) else (outs,)
        loss = sum((o.float() * torch.linspace(0.5, 1.5, o.numel()).view(o.shape)).sum() for o in outs)
        if backward_in_autocast:
            loss.backward()
    if not backward_in_autocast:
        loss.backward()
    return outs, {k: v.grad for k, v in leaves.items() if v.grad is not None}


def assert_same(outs, grads, ref_outs, ref_grads, rtol=1e-5):
    for o, r in zip(outs, ref_outs):
        assert o.dtype == torch.float32
        torch.testing.assert_close(o, r, rtol=rtol, atol=rtol * r.abs().max().item())
    assert grads.keys() == ref_grads.keys()
    for k in grads:
        assert torch.isfinite(grads[k]).all(), k
        torch.testing.assert_close(grads[k], ref_grads[k], rtol=rtol, atol=rtol * ref_grads[k].abs().max().item())


def render_scene(batch=2, num=150, cams=2, seed=0):
    """A batch of scenes with SH degree 3 colours in front of `cams` cameras, 0.1 - 64 m away."""
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(batch, num, 3, generator=gen) * torch.tensor([12.0, 6.0, 3.0]) + torch.tensor([-2.0, -3, -1.5])
    view = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # looking along +x
    viewmats = view.repeat(batch, cams, 1, 1)
    viewmats[:, 1, 0, 3] = 0.3
    Ks = torch.tensor([[20.0, 0, 20], [0, 20, 15], [0, 0, 1]]).repeat(batch, cams, 1, 1)
    return dict(means=means, quats=torch.randn(batch, num, 4, generator=gen),
                scales=0.05 + 0.4 * torch.rand(batch, num, 3, generator=gen),
                opacities=0.05 + 0.9 * torch.rand(batch, num, generator=gen),
                colors=0.3 * torch.randn(batch, num, 16, 3, generator=gen), viewmats=viewmats, Ks=Ks,
                background=torch.rand(batch, cams, 3, generator=gen))  # fmt: skip


def _render(**kw):
    out = render(**kw, width=40, height=30, near=0.1, far=64.0, backend="torch")
    return out.rgb, out.depth, out.alpha


@pytest.mark.parametrize("dtype", HALF)
def test_the_renderer_renders_in_float32_under_autocast(dtype):
    scene = render_scene()
    ref = run(_render, scene, None)
    assert ref[0][2].max() > 0.9  # some pixels saturate: the T stop and the clamp are exercised
    assert_same(*run(_render, scene, dtype), *ref)
    # Half-precision inputs (a decoder's outputs) are cast up; the leaves get gradients in their own dtype.
    halves = {k: v.to(dtype) for k, v in scene.items()}
    outs, grads = run(_render, halves, dtype)
    assert all(o.dtype == torch.float32 for o in outs) and grads["means"].dtype == dtype
    assert all(torch.isfinite(g.float()).all() for g in grads.values())


def _splat(**kw):
    return splat_semantics(**kw, pc_min=(-4.0, -4.0, -1.0), voxel_size=0.5, grid=(16, 16, 4), pairs_per_chunk=500)


@pytest.mark.parametrize("dtype", HALF)
def test_the_occupancy_splatting_and_its_recomputing_backward_run_in_float32(dtype):
    gen = torch.Generator().manual_seed(1)
    g = 60
    inputs = dict(means=torch.rand(g, 3, generator=gen) * torch.tensor([8.0, 8.0, 2.0]) - torch.tensor([4, 4, 1.0]),
                  scales=0.1 + 0.5 * torch.rand(g, 3, generator=gen),
                  quats=torch.nn.functional.normalize(torch.randn(g, 4, generator=gen), dim=-1),
                  opacities=torch.rand(g, generator=gen), semantics=torch.rand(g, 5, generator=gen))  # fmt: skip
    ref = run(_splat, inputs, None)
    assert_same(*run(_splat, inputs, dtype), *ref)
    assert_same(*run(_splat, inputs, dtype, backward_in_autocast=True), *ref)


def _conv_inputs(seed=0, count=300):
    gen = torch.Generator().manual_seed(seed)
    batch = torch.randint(0, 2, (count, 1), generator=gen)
    coords = torch.cat([batch, torch.randint(0, 10, (count, 3), generator=gen)], 1)
    return coords, torch.randn(count, 16, generator=gen)


@pytest.mark.parametrize("dtype", HALF)
def test_the_sparse_convolution_accumulates_in_float32(dtype):
    torch.manual_seed(0)
    conv = SubMConv3d(16, 8, kernel_size=3)
    coords, feats = _conv_inputs()
    ref = run(lambda features: conv(features, coords, (10, 10, 10)), {"features": feats}, None)
    conv.zero_grad()
    outs, grads = run(lambda features: conv(features, coords, (10, 10, 10)), {"features": feats}, dtype)
    tol = CONV_TOLERANCE[dtype]
    assert outs[0].dtype == torch.float32
    assert (outs[0] - ref[0][0]).abs().max() <= tol * ref[0][0].abs().max()
    assert torch.isfinite(grads["features"]).all() and torch.isfinite(conv.weight.grad).all()
    assert (grads["features"] - ref[1]["features"]).abs().max() <= tol * ref[1]["features"].abs().max()


def _cameras(b=1, n=2):
    intrinsics = torch.tensor([[500.0, 0, 400], [0, 500, 225], [0, 0, 1]]).repeat(b, n, 1, 1)
    cam2lidar = torch.eye(4).repeat(b, n, 1, 1)
    optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for i in range(n):
        a = math.pi * i
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        cam2lidar[:, i, :3, :3] = yaw @ optical
    cam2lidar[:, :, :3, 3] = torch.tensor([1.2, 0.3, 1.6])
    return intrinsics, cam2lidar


@pytest.mark.parametrize("dtype", HALF)
def test_camera_geometry_and_projection_stay_float32(dtype):
    intrinsics, cam2lidar = _cameras()
    points = torch.rand(1, 50, 9, 3) * torch.tensor([100.0, 100.0, 8.0]) - torch.tensor([50.0, 50.0, 4.0])
    ref_l2i = lidar_to_image(intrinsics, cam2lidar)
    ref_uv, ref_valid = project(points, ref_l2i, (450, 800))
    with torch.autocast("cpu", dtype=dtype):
        # Half-precision inputs as well: what a caller casting to the feature dtype would hand in.
        l2i = lidar_to_image(intrinsics.to(dtype), cam2lidar.to(dtype))
        uv, valid = project(points, l2i, (450, 800))
        kp = key_points(points[:, :, 0], torch.tensor([1.0, 0, 0, 0]).expand(1, 50, 4), torch.ones(1, 50, 3),
                        torch.zeros(1, 50, 2, 3, dtype=dtype))  # fmt: skip
    assert l2i.dtype == uv.dtype == kp.dtype == torch.float32
    torch.testing.assert_close(lidar_to_image(intrinsics, cam2lidar), ref_l2i)
    with torch.autocast("cpu", dtype=dtype):
        uv32, valid32 = project(points, ref_l2i, (450, 800))
    torch.testing.assert_close(uv32, ref_uv)
    assert torch.equal(valid32, ref_valid)
    torch.testing.assert_close(kp, points[:, :, :1].expand(1, 50, 2, 3))
    # From half-precision poses: the inputs' rounding only (a 4x4 in bf16 moves a point by millimetres).
    assert (uv - ref_uv)[valid & ref_valid].abs().max() < (40.0 if dtype == torch.bfloat16 else 5.0)


@pytest.mark.parametrize("dtype", HALF)
def test_the_deformable_attention_receives_float32_geometry_and_has_finite_gradients(dtype):
    torch.manual_seed(0)
    module = DeformableAggregation(32, strides=(8, 16), num_groups=4, attn_drop=0.0)
    torch.nn.init.normal_(module.weights_fc.weight, std=0.1)  # non-uniform attention
    intrinsics, cam2lidar = _cameras()
    k = 40
    gaussians = Gaussians(means=torch.rand(1, k, 3) * 40 - 20, quats=torch.tensor([1.0, 0, 0, 0]).expand(1, k, 4),
                          scales=torch.full((1, k, 3), 0.5), opacities=torch.ones(1, k), colors=None)  # fmt: skip
    inputs = dict(queries=torch.randn(1, k, 32), anchor_embed=torch.randn(1, k, 32),
                  f0=torch.randn(1, 2, 32, 56, 100), f1=torch.randn(1, 2, 32, 28, 50))  # fmt: skip

    def fn(queries, anchor_embed, f0, f1):
        return module(queries, anchor_embed, gaussians, [f0, f1], intrinsics, cam2lidar, (450, 800))

    ref_outs, ref_grads = run(fn, inputs, None)
    module.zero_grad()
    outs, grads = run(fn, inputs, dtype)
    assert all(torch.isfinite(g).all() for g in grads.values())
    assert all(torch.isfinite(p.grad).all() for p in module.parameters() if p.grad is not None)
    error = (outs[0].float() - ref_outs[0]).abs().max() / ref_outs[0].abs().max()
    assert error <= ATTENTION_TOLERANCE[dtype]  # half-precision linear layers and feature sums


def test_the_models_hand_float32_cameras_to_their_attention_under_autocast():
    from dataclasses import replace

    from sqs.model.detector import SparseBEVDetector
    from sqs.model.detector_config import PRESETS as DETECTOR_PRESETS
    from sqs.model.pretrainer import SQSPretrainer
    from sqs.model.pretrainer_config import PRESETS
    from sqs.model.sparsebev import AdaptiveSampling

    torch.manual_seed(0)
    intrinsics, cam2lidar = _cameras()
    images = torch.randint(0, 256, (1, 2, 32, 64, 3), dtype=torch.uint8)
    intrinsics = intrinsics * torch.tensor([64 / 800, 32 / 450, 1.0])[:, None]
    pre = SQSPretrainer(replace(PRESETS["demo"], depth=18, num_gaussians=32, embed_dims=32, ffn_dims=64))
    det = SparseBEVDetector(DETECTOR_PRESETS["tiny"]).eval()
    seen = []
    for m in pre.modules():
        if isinstance(m, DeformableAggregation):  # (queries, anchor_embed, gaussians, maps, intrinsics, cam2lidar)
            m.register_forward_hook(lambda m, args, out: seen.append((args[4].dtype, args[5].dtype)))
    for m in det.modules():
        if isinstance(m, AdaptiveSampling):  # (queries, box_code, maps, lidar2img, image_hw)
            m.register_forward_hook(lambda m, args, out: seen.append((args[3].dtype,)))
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        assert pre.encode_images(images)[0].dtype == torch.bfloat16  # the features are half precision
        pre(images, intrinsics, cam2lidar)
        det(images, intrinsics, cam2lidar)
    assert len(seen) == pre.cfg.num_layers + det.cfg.num_layers
    assert all(d == torch.float32 for row in seen for d in row), seen


@pytest.mark.parametrize("dtype", HALF)
def test_knn_is_exact_under_autocast(dtype):
    torch.manual_seed(0)
    extent = torch.tensor([100.0, 100.0, 8.0])
    points = torch.rand(1, 3000, 3) * extent - extent / 2  # GaussianFormer-like density over the range
    queries = torch.rand(1, 400, 3) * extent - extent / 2
    with torch.autocast("cpu", dtype=dtype):
        idx, dist, valid = knn(queries, points, 16)
    assert dist.dtype == torch.float32 and valid.all()
    ref_d, ref_i = torch.cdist(queries.double(), points.double()).topk(16, largest=False)
    torch.testing.assert_close(dist.double(), ref_d, atol=1e-4, rtol=1e-5)
    gap = ref_d[..., 1:] - ref_d[..., :-1]
    unambiguous = torch.ones_like(valid)
    unambiguous[..., 1:] &= gap > 1e-4
    unambiguous[..., :-1] &= gap > 1e-4
    assert (idx == ref_i)[unambiguous].all()  # every query keeps its exact 16 neighbours


def test_full_precision_regions_turn_tf32_off_and_restore_the_callers_setting():
    from sqs.model import precision

    inside = []

    @precision.full_precision
    def probe(x):
        inside.append((torch.get_float32_matmul_precision(), torch.is_autocast_enabled("cpu"), x.dtype))
        return x

    saved = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("high")  # TF32 allowed on CUDA, bf16 passes on CPU
        with torch.autocast("cpu", dtype=torch.bfloat16):
            probe(torch.zeros(2, dtype=torch.bfloat16))
            probe(torch.zeros(2, dtype=torch.float64))
            assert torch.is_autocast_enabled("cpu")
        assert torch.get_float32_matmul_precision() == "high"
    finally:
        torch.set_float32_matmul_precision(saved)
    assert inside == [("highest", False, torch.float32), ("highest", False, torch.float64)]
