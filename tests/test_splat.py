"""The Gaussian splatting renderer: closed forms, the tiled renderer against brute force, gradients, edge cases."""

import fcntl
import importlib
import importlib.abc
import importlib.machinery
import math
import sys
import types

import pytest
import torch

from sqs.model.splat import RenderOutput, render
from sqs.model.splat import gsplat_backend
from sqs.model.splat.gsplat_backend import render_gsplat
from sqs.model.splat.project import project
from sqs.model.splat.sh import SH_C0, SH_C1, rgb_to_sh0, sh_to_rgb, view_colors
from sqs.model.splat.tiles import bin_gaussians
from sqs.model.splat.torch_backend import _RasterizeTiles, rasterize_torch

F64 = torch.float64
render_module = importlib.import_module("sqs.model.splat.render")  # the module; `render` is the function
render_fn = render


def look_at_viewmats(yaws, positions, dtype=F64):
    """(C, 4, 4) world -> camera for level cameras (world z up) with the given yaws (rad) and centres."""
    views = []
    for yaw, pos in zip(yaws, positions):
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=dtype)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=dtype)
        down = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
        rot = torch.stack([right, down, fwd])
        view = torch.eye(4, dtype=dtype)
        view[:3, :3] = rot
        view[:3, 3] = -rot @ torch.as_tensor(pos, dtype=dtype)
        views.append(view)
    return torch.stack(views)


def intrinsics(f, cx, cy, num=1, dtype=F64):
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=dtype).expand(num, 3, 3).clone()


def random_scene(num=120, num_cams=2, seed=0, dtype=F64, sh_coeffs=None, dense_cluster=True):
    """Gaussians in front of two cameras looking along +x (world z up), a few behind them, some off-image,
    and (optionally) a tight opaque cluster so that some pixels reach the T <= 1e-4 stop."""
    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(num, 3, generator=gen, dtype=dtype) * torch.tensor([8.0, 6.0, 3.0], dtype=dtype)
    means += torch.tensor([-1.0, -3.0, -1.5], dtype=dtype)  # x in [-1, 7]: some behind the cameras
    scales = 0.05 + 0.4 * torch.rand(num, 3, generator=gen, dtype=dtype)
    opacities = 0.05 + 0.9 * torch.rand(num, generator=gen, dtype=dtype)
    if dense_cluster:
        c = num // 3
        means[:c] = torch.tensor([4.0, 0.0, 0.0], dtype=dtype) + 0.3 * torch.randn(c, 3, generator=gen, dtype=dtype)
        opacities[:c] = 0.6 + 0.35 * torch.rand(c, generator=gen, dtype=dtype)
        scales[:c] = 0.2 + 0.3 * torch.rand(c, 3, generator=gen, dtype=dtype)
    quats = torch.randn(num, 4, generator=gen, dtype=dtype)
    if sh_coeffs is None:
        colors = torch.rand(num, 3, generator=gen, dtype=dtype)
    else:
        colors = 0.5 * torch.randn(num, sh_coeffs, 3, generator=gen, dtype=dtype)
    yaws = [0.1 * i for i in range(num_cams)]
    viewmats = look_at_viewmats(yaws, [(0.0, 0.2 * i, 0.0) for i in range(num_cams)], dtype)
    Ks = intrinsics(18.0, 18.5, 14.0, num_cams, dtype)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmats=viewmats, Ks=Ks)  # fmt: skip


WIDTH, HEIGHT = 37, 29  # not multiples of any tile size


def loss_of(out: RenderOutput) -> torch.Tensor:
    """A loss that touches every output with non-uniform weights."""
    w = torch.linspace(0.5, 1.5, out.alpha.numel(), dtype=out.alpha.dtype).reshape(out.alpha.shape)
    return (out.rgb.square().sum(-1) * w).sum() + (0.1 * out.depth * w).sum() + (out.alpha * w.flip(-1)).sum()


def grads(scene, backend, names=("means", "quats", "scales", "opacities", "colors"), **kw):
    inputs = {k: (v.clone().requires_grad_(True) if k in names else v) for k, v in scene.items()}
    out = render_fn(**inputs, width=kw.pop("width", WIDTH), height=kw.pop("height", HEIGHT), backend=backend, **kw)
    if out.alpha.dim() == 4:  # batched: the same loss per sample as an unbatched call would use
        sum(loss_of(RenderOutput(out.rgb[i], out.depth[i], out.alpha[i])) for i in range(len(out.rgb))).backward()
    else:
        loss_of(out).backward()
    return out, {k: inputs[k].grad for k in names}


# ---------------------------------------------------------------------------------------------------------
# Closed forms


def test_single_isotropic_gaussian_matches_closed_form():
    z0, s, o, f = 4.0, 0.3, 0.8, 20.0
    width, height = 24, 20
    color = torch.tensor([[0.2, 0.5, 0.9]], dtype=F64)
    out = render_fn(
        means=torch.tensor([[0.0, 0.0, z0]], dtype=F64), quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64),
        scales=torch.full((1, 3), s, dtype=F64), opacities=torch.tensor([o], dtype=F64), colors=color,
        viewmats=torch.eye(4, dtype=F64)[None], Ks=intrinsics(f, 11.3, 9.6), width=width, height=height,
        backend="torch",
    )  # fmt: skip
    ys, xs = torch.meshgrid(torch.arange(height, dtype=F64) + 0.5, torch.arange(width, dtype=F64) + 0.5,
                            indexing="ij")  # fmt: skip
    r2 = (xs - 11.3) ** 2 + (ys - 9.6) ** 2
    var = (f * s / z0) ** 2 + 0.3  # projected variance (on the optical axis) plus the low-pass
    alpha = torch.clamp(o * torch.exp(-0.5 * r2 / var), max=0.999)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    assert (alpha == 0).any() and (alpha > 0).sum() > 50  # the footprint is inside the image, with a rim
    torch.testing.assert_close(out.alpha[0], alpha, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.rgb[0], alpha[..., None] * color[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.depth[0], alpha * z0, rtol=0, atol=1e-12)
    peak = out.alpha[0].argmax()
    assert (peak // width, peak % width) == (9, 11)  # the pixel whose centre is nearest the mean


def test_two_overlapping_gaussians_composite_front_to_back():
    f, width, height = 20.0, 16, 16
    means = torch.tensor([[0.0, 0.0, 6.0], [0.0, 0.0, 3.0]], dtype=F64)  # listed back first
    colors = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=F64)
    opac = torch.tensor([0.7, 0.6], dtype=F64)
    args = dict(quats=torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=F64), scales=torch.full((2, 3), 0.5, dtype=F64),
                viewmats=torch.eye(4, dtype=F64)[None], Ks=intrinsics(f, 8.5, 8.5), width=width, height=height,
                background=torch.tensor([0.1, 0.2, 0.3], dtype=F64), backend="torch")  # fmt: skip
    out = render_fn(means=means, opacities=opac, colors=colors, **args)
    swapped = render_fn(means=means.flip(0), opacities=opac.flip(0), colors=colors.flip(0), **args)
    # The centre pixel (8, 8) sits exactly on both means: alpha = opacity there.
    a_front, a_back = 0.6, 0.7
    t_final = (1 - a_front) * (1 - a_back)
    expected_rgb = a_front * colors[1] + (1 - a_front) * a_back * colors[0] + t_final * args["background"]
    torch.testing.assert_close(out.rgb[0, 8, 8], expected_rgb, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.depth[0, 8, 8], torch.tensor(a_front * 3 + (1 - a_front) * a_back * 6,
                                                                dtype=F64), rtol=0, atol=1e-12)  # fmt: skip
    torch.testing.assert_close(out.alpha[0, 8, 8], torch.tensor(1 - t_final, dtype=F64), rtol=0, atol=1e-12)
    for k in ("rgb", "depth", "alpha"):  # order comes from depth, not from the input order
        torch.testing.assert_close(getattr(out, k), getattr(swapped, k), rtol=0, atol=1e-12)


def test_pixel_stops_before_the_gaussian_that_would_take_t_below_1e4():
    # Five Gaussians of opacity 0.92 on the optical axis: T goes 0.08, 0.0064, 0.000512, then 4.1e-5 <= 1e-4,
    # so the centre pixel composites the first three only.
    z = torch.tensor([2.0, 3.0, 4.0, 5.0, 6.0], dtype=F64)
    colors = torch.eye(5, 3, dtype=F64) + 0.1
    out = render_fn(
        means=torch.stack([torch.zeros(5, dtype=F64), torch.zeros(5, dtype=F64), z], dim=1),
        quats=torch.tensor([[1.0, 0, 0, 0]] * 5, dtype=F64), scales=torch.full((5, 3), 0.5, dtype=F64),
        opacities=torch.full((5,), 0.92, dtype=F64), colors=colors, viewmats=torch.eye(4, dtype=F64)[None],
        Ks=intrinsics(20.0, 8.5, 8.5), width=16, height=16, backend="torch", tile_size=4,
    )  # fmt: skip
    w = torch.tensor([0.92, 0.92 * 0.08, 0.92 * 0.0064], dtype=F64)
    torch.testing.assert_close(out.alpha[0, 8, 8], 1 - torch.tensor(0.000512, dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(out.rgb[0, 8, 8], w @ colors[:3], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.depth[0, 8, 8], w @ z[:3], rtol=0, atol=1e-12)


def test_opaque_gaussian_depth_is_its_camera_z():
    # A large opaque Gaussian seen by a rotated, translated camera: depth / alpha is its camera-space z.
    viewmats = look_at_viewmats([0.7], [(1.0, -2.0, 0.5)])
    centre = torch.tensor([1.0 + 5 * math.cos(0.7), -2.0 + 5 * math.sin(0.7), 0.5], dtype=F64)
    out = render_fn(
        means=(centre + torch.tensor([0.3, 0.0, 0.2], dtype=F64))[None],
        quats=torch.tensor([[0.9, 0.1, -0.2, 0.3]], dtype=F64), scales=torch.tensor([[9.0, 8.0, 12.0]], dtype=F64),
        opacities=torch.tensor([1.0], dtype=F64), colors=torch.tensor([[0.3, 0.3, 0.3]], dtype=F64),
        viewmats=viewmats, Ks=intrinsics(20.0, 12.0, 10.0), width=24, height=20, backend="torch",
    )  # fmt: skip
    cam_z = (viewmats[0, :3, :3] @ (centre + torch.tensor([0.3, 0.0, 0.2], dtype=F64)) + viewmats[0, :3, 3])[2]
    assert out.alpha.min() > 0.5 and (out.alpha == 0.999).any()  # it covers the image; opacity 1 is clamped
    torch.testing.assert_close(out.depth / out.alpha, torch.full_like(out.depth, cam_z.item()), rtol=1e-12, atol=0)


# ---------------------------------------------------------------------------------------------------------
# Tiled renderer against brute force


@pytest.mark.parametrize("seed", [0, 1])
def test_tiled_equals_dense_for_any_tile_size_and_depth_batch(seed):
    scene = random_scene(seed=seed)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.5, 1.0]], dtype=F64)
    dense, dense_grads = grads(scene, "dense", background=bg)
    # The scene exercises the rules: faint pixels, pixels near saturation (the T stop), culled Gaussians.
    assert (dense.alpha > 0.9995).any() and (dense.alpha < 0.5).any()
    for tile_size, depth_batch in [(4, 3), (8, 32), (16, 7)]:
        inputs = {k: v.clone().requires_grad_(True) for k, v in scene.items() if k not in ("viewmats", "Ks")}
        gauss = [inputs[k][None] for k in ("means", "quats", "scales", "opacities")]
        proj = project(*gauss, scene["viewmats"][None], scene["Ks"][None], WIDTH, HEIGHT)
        cols = view_colors(inputs["colors"][None], inputs["means"][None], scene["viewmats"][None])
        feats, trans = rasterize_torch(proj, inputs["opacities"][None], cols, WIDTH, HEIGHT, tile_size,
                                       depth_batch, chunk=2000)  # fmt: skip
        out = RenderOutput(rgb=(feats[..., :3] + trans[..., None] * bg[None, :, None, None])[0],
                           depth=feats[0, ..., 3], alpha=1 - trans[0])  # fmt: skip
        for k in ("rgb", "depth", "alpha"):
            torch.testing.assert_close(getattr(out, k), getattr(dense, k), rtol=0, atol=1e-6)
        loss_of(out).backward()
        for k, g in dense_grads.items():
            torch.testing.assert_close(inputs[k].grad, g, rtol=1e-6, atol=1e-6 * g.abs().max().item())


def test_tiled_equals_dense_with_sh_colours_and_batch():
    scene = random_scene(num=60, seed=3, sh_coeffs=16)
    batch = {k: torch.stack([v, random_scene(num=60, seed=4, sh_coeffs=16)[k]]) for k, v in scene.items()}
    tiled, tiled_grads = grads(batch, "torch")
    dense, dense_grads = grads(batch, "dense")
    for k in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(tiled, k), getattr(dense, k), rtol=0, atol=1e-6)
    for k, g in dense_grads.items():
        torch.testing.assert_close(tiled_grads[k], g, rtol=1e-6, atol=1e-6 * g.abs().max().item())


def test_float32_close_to_float64():
    scene = random_scene(num=200, seed=5)
    out64 = render_fn(**scene, width=WIDTH, height=HEIGHT, backend="torch")
    out32 = render_fn(**{k: v.float() for k, v in scene.items()}, width=WIDTH, height=HEIGHT, backend="torch")
    for k in ("rgb", "alpha"):
        assert (getattr(out32, k).double() - getattr(out64, k)).abs().mean() < 1e-6
    assert (out32.depth.double() - out64.depth).abs().mean() < 1e-5


# ---------------------------------------------------------------------------------------------------------
# Gradients


def test_gradcheck_full_render():
    scene = random_scene(num=4, num_cams=2, seed=7, dense_cluster=False)
    scene["means"] = torch.tensor([[4.0, 0.1, 0.0], [5.0, -0.3, 0.2], [4.5, 0.4, -0.3], [6.0, 0.0, 0.1]], dtype=F64)
    scene["opacities"] = torch.tensor([0.5, 0.7, 0.4, 0.6], dtype=F64)
    scene["scales"] = torch.tensor([[0.3, 0.4, 0.5]] * 4, dtype=F64)
    scene["Ks"] = intrinsics(5.0, 4.0, 3.0, 2)
    names = ("means", "quats", "scales", "opacities", "colors")

    def fn(*xs):
        out = render_fn(**{**scene, **dict(zip(names, xs))}, width=8, height=6, backend="torch", tile_size=4)
        return out.rgb, out.depth, out.alpha

    inputs = tuple(scene[k].clone().requires_grad_(True) for k in names)
    # fast_mode checks vᵀ J u for random u, v: one backward instead of one per output pixel.
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


def test_gradcheck_compositing_with_saturation():
    # The compositor alone on fixed bins, several rounds per tile and pixels that hit the T <= 1e-4 stop.
    gen = torch.Generator().manual_seed(11)
    n, width, height = 10, 5, 4
    means2d = torch.rand(n, 2, generator=gen, dtype=F64) * torch.tensor([width, height], dtype=F64)
    conics = torch.stack([torch.full((n,), 0.15, dtype=F64), 0.02 * torch.randn(n, generator=gen, dtype=F64),
                          torch.full((n,), 0.2, dtype=F64)], dim=1)  # fmt: skip
    opac = 0.5 + 0.45 * torch.rand(n, generator=gen, dtype=F64)
    depths = torch.rand(n, generator=gen, dtype=F64) * 5 + 1
    feats = torch.rand(n, 4, generator=gen, dtype=F64)
    bins = bin_gaussians(means2d, conics, opac, torch.full((n, 2), 20), depths, torch.zeros(n, dtype=torch.long),
                         1, width, height, 4, 3)  # fmt: skip
    table = torch.cat([means2d, conics, opac[:, None], feats], 1).requires_grad_(True)
    final = _RasterizeTiles.apply(table, bins, width, height, 100)[1]
    assert (final.detach() < 1e-3).any()  # some pixels stop before the end of their lists
    assert torch.autograd.gradcheck(lambda t: _RasterizeTiles.apply(t, bins, width, height, 100), (table,),
                                    eps=1e-7, atol=1e-6, rtol=1e-5)  # fmt: skip


# ---------------------------------------------------------------------------------------------------------
# Edge cases


def _assert_finite_step(scene, **kw):
    out, g = grads(scene, "torch", **kw)
    for k in ("rgb", "depth", "alpha"):
        assert torch.isfinite(getattr(out, k)).all(), k
    for k, v in g.items():
        assert v is not None and torch.isfinite(v).all(), k
    return out, g


def test_empty_scene_renders_background():
    scene = random_scene(num=0)
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=F64)
    out, g = _assert_finite_step(scene, background=bg)
    assert out.rgb.shape == (2, HEIGHT, WIDTH, 3)
    torch.testing.assert_close(out.rgb, bg.expand_as(out.rgb))
    assert (out.depth == 0).all() and (out.alpha == 0).all()


def test_gaussians_behind_the_camera_are_culled():
    scene = random_scene(num=20, dense_cluster=False)
    scene["means"][:, 0] = -torch.rand(20, dtype=F64) * 5 - 0.001  # all behind both cameras (x < 0)
    scene["means"][:, 1] = 0.0
    out, g = _assert_finite_step(scene)
    assert (out.alpha == 0).all() and (out.rgb == 0).all()
    assert all((v == 0).all() for v in g.values())


def test_near_and_far_cull_by_camera_z():
    scene = random_scene(num=80, num_cams=1, seed=12, dense_cluster=False)
    near, far = 2.0, 5.0
    out = render_fn(**scene, width=WIDTH, height=HEIGHT, near=near, far=far, backend="torch")
    cam_z = scene["means"] @ scene["viewmats"][0, :3, :3].T + scene["viewmats"][0, :3, 3]
    keep = (cam_z[:, 2] >= near) & (cam_z[:, 2] <= far)
    assert 10 < keep.sum() < 70
    subset = {k: (v[keep] if k not in ("viewmats", "Ks") else v) for k, v in scene.items()}
    expected = render_fn(**subset, width=WIDTH, height=HEIGHT, backend="torch")  # default near, far
    for k in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(out, k), getattr(expected, k), rtol=0, atol=1e-12)


def test_degenerate_scales_extreme_opacities_and_quats_are_finite():
    scene = random_scene(num=40, seed=9)
    scene["scales"][:5] = 0.0  # points: the 0.3 px low-pass alone
    scene["scales"][5:10] = torch.tensor([1e-9, 1.0, 1e-9], dtype=F64)  # needles
    scene["scales"][10:12] = 1e3  # huge
    scene["opacities"][12:16] = 1.0  # clamped to 0.999
    scene["opacities"][16:20] = 0.0  # invisible
    scene["opacities"][20:22] = 1 / 255  # exactly at the threshold
    scene["quats"][22:24] = 0.0  # no rotation information
    scene["means"][24] = scene["viewmats"].new_tensor([0.0, 0.0, 0.0])  # on a camera centre
    scene["means"][25] = scene["viewmats"].new_tensor([0.005, 0.0, 0.0])  # just in front, closer than near
    _assert_finite_step(scene)
    scene["colors"] = 0.3 * torch.randn(40, 9, 3, dtype=F64)  # SH colours: zero-length view directions
    _assert_finite_step(scene)


# ---------------------------------------------------------------------------------------------------------
# Batch, SH, backends, validation


def test_batch_equals_per_sample_calls():
    samples = [random_scene(num=50, seed=s) for s in (1, 2)]
    samples[1]["viewmats"] = look_at_viewmats([0.3, -0.4], [(0.5, 0, 0), (0, 1, 0)])
    batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
    out_b, g_b = grads(batch, "torch", background=torch.tensor([0.5, 0.5, 0.5], dtype=F64))
    assert out_b.rgb.shape == (2, 2, HEIGHT, WIDTH, 3) and out_b.depth.shape == (2, 2, HEIGHT, WIDTH)
    for i, s in enumerate(samples):
        out_i, g_i = grads(s, "torch", background=torch.tensor([0.5, 0.5, 0.5], dtype=F64))
        for k in ("rgb", "depth", "alpha"):
            torch.testing.assert_close(getattr(out_b, k)[i], getattr(out_i, k), rtol=0, atol=1e-12)
        for k in g_i:
            torch.testing.assert_close(g_b[k][i], g_i[k], rtol=1e-10, atol=1e-12)


def test_sh_degree0_equals_rgb_through_gsplat_convention():
    scene = random_scene(num=80, seed=6)
    rgb = render_fn(**scene, width=WIDTH, height=HEIGHT, backend="torch")
    sh = render_fn(**{**scene, "colors": rgb_to_sh0(scene["colors"])}, width=WIDTH, height=HEIGHT, backend="torch")
    for k in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(sh, k), getattr(rgb, k), rtol=0, atol=1e-12)
    # gsplat's convention: colour = SH_C0 * c0 + 0.5, clamped at 0 from below.
    c0 = torch.tensor([[[-3.0, 0.0, 1.0]]], dtype=F64)
    expected = torch.tensor([0.0, 0.5, 0.5 + SH_C0], dtype=F64)
    torch.testing.assert_close(sh_to_rgb(c0, torch.tensor([1.0, 2.0, 3.0], dtype=F64))[0], expected)


def test_sh_degree1_is_evaluated_from_the_camera_centre():
    coeffs = torch.zeros(1, 4, 3, dtype=F64)
    coeffs[0, 1:, 0] = torch.tensor([1.0, 2.0, 3.0], dtype=F64)  # red varies with the view direction
    means = torch.tensor([[2.0, 3.0, 1.0]], dtype=F64)
    viewmats = look_at_viewmats([0.0, 1.2], [(-1.0, 0.5, 0.0), (0.5, -2.0, 0.3)])
    cols = view_colors(coeffs[None], means[None], viewmats[None])[0, :, 0]  # (C, 3)
    for c, centre in enumerate([(-1.0, 0.5, 0.0), (0.5, -2.0, 0.3)]):
        x, y, z = torch.nn.functional.normalize(means[0] - torch.tensor(centre, dtype=F64), dim=0)
        red = SH_C1 * (-y * 1.0 + z * 2.0 - x * 3.0) + 0.5
        torch.testing.assert_close(cols[c], torch.tensor([max(red.item(), 0.0), 0.5, 0.5], dtype=F64))


def test_auto_backend_on_cpu_never_imports_gsplat(monkeypatch):
    def refuse():
        raise AssertionError("gsplat must not be imported on a CPU path")

    monkeypatch.setattr(render_module, "gsplat_extension", refuse)
    scene = random_scene(num=10)
    out = render_fn(**scene, width=WIDTH, height=HEIGHT)  # backend="auto"
    assert out.rgb.shape == (2, HEIGHT, WIDTH, 3)
    with pytest.raises(ValueError, match="CUDA"):
        render_fn(**scene, width=WIDTH, height=HEIGHT, backend="gsplat")


class FakeGsplat(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Stands in for an installed gsplat: `gsplat` and `gsplat.cuda` import; importing `gsplat.cuda._backend`
    (the import that builds or loads the CUDA extension) gives `_C = extension`, or raises `error`. While that
    import runs, it records whether another process could have taken the build lock."""

    NAMES = ("gsplat", "gsplat.cuda", "gsplat.cuda._backend")

    def __init__(self, extension=None, error: Exception | None = None, lock_path: str = ""):
        self.extension, self.error, self.lock_path = extension, error, lock_path
        self.lock_was_free: list[bool] = []

    def find_spec(self, name, path=None, target=None):
        return importlib.machinery.ModuleSpec(name, self, is_package=name != self.NAMES[2]) if name in self.NAMES \
            else None  # fmt: skip

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        if module.__name__ != self.NAMES[2]:
            return
        with open(self.lock_path, "a") as other:  # a second open file: flock excludes it like another process
            try:
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self.lock_was_free.append(True)
            except BlockingIOError:
                self.lock_was_free.append(False)
        if self.error is not None:
            raise self.error
        module._C = self.extension


@pytest.fixture
def fake_gsplat(monkeypatch, tmp_path):
    """Install a FakeGsplat (call the fixture's value with its arguments); CUDA-like inputs for the chooser."""
    for name in FakeGsplat.NAMES:
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.setattr(gsplat_backend, "BUILD_LOCK", str(tmp_path / "build.lock"))
    monkeypatch.setattr(render_module, "_warned", set())
    gsplat_backend.gsplat_extension.cache_clear()

    def install(**kw):
        fake = FakeGsplat(lock_path=str(tmp_path / "build.lock"), **kw)
        monkeypatch.setattr(sys, "meta_path", [fake, *sys.meta_path])
        return fake

    yield install
    gsplat_backend.gsplat_extension.cache_clear()
    for name in FakeGsplat.NAMES:  # imported through the fake: gone with it
        sys.modules.pop(name, None)


CUDA_LIKE = types.SimpleNamespace(is_cuda=True, dtype=torch.float32, device=torch.device("cuda", 0))


@pytest.mark.parametrize("extension, error, reason", [
    (None, None, "no CUDA toolkit"),  # gsplat's _backend: no toolkit, `_C = None`
    (None, ImportError("gsplat_cuda.so: cannot open shared object file"), "cannot open shared object"),  # failed build
])  # fmt: skip
def test_auto_falls_back_to_torch_with_one_warning_when_gsplats_extension_is_absent(fake_gsplat, caplog, extension,
                                                                                     error, reason):  # fmt: skip
    fake = fake_gsplat(extension=extension, error=error)
    with caplog.at_level("WARNING", logger="sqs.model.splat"):
        assert render_module._choose_backend("auto", CUDA_LIKE) == "torch"
        assert render_module._choose_backend("auto", CUDA_LIKE) == "torch"
    assert len(caplog.records) == 1 and reason in caplog.records[0].getMessage()
    assert "torch backend" in caplog.records[0].getMessage()
    assert fake.lock_was_free == [False]  # loaded once, under the node's build lock
    with pytest.raises(ValueError, match=reason):
        render_module._choose_backend("gsplat", CUDA_LIKE)
    # CPU inputs never reach gsplat at all.
    assert render_module._choose_backend("auto", torch.zeros(1)) == "torch" and fake.lock_was_free == [False]


def test_auto_picks_gsplat_once_its_extension_is_loaded(fake_gsplat, caplog):
    fake = fake_gsplat(extension=types.SimpleNamespace(name="gsplat_cuda"))
    with caplog.at_level("WARNING", logger="sqs.model.splat"):
        assert render_module._choose_backend("auto", CUDA_LIKE) == "gsplat"
        assert render_module._choose_backend("gsplat", CUDA_LIKE) == "gsplat"
    assert not caplog.records and fake.lock_was_free == [False]
    assert render_module._choose_backend("auto", types.SimpleNamespace(is_cuda=True, dtype=torch.float64)) == "torch"


def test_gsplat_adapter_maps_outputs_to_our_convention(monkeypatch):
    """The adapter's plumbing against a stand-in that follows gsplat.rasterization's documented contract
    (render_mode "RGB+D": depth is the last channel, background on colour channels only, alphas [..., 1]).
    The real parity check against gsplat on a GPU is bench/render_gpu.py."""
    calls = []

    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane,
                      far_plane, eps2d, sh_degree, tile_size, backgrounds, render_mode, rasterize_mode):  # fmt: skip
        calls.append((render_mode, sh_degree, tuple(backgrounds.shape)))
        assert render_mode == "RGB+D" and rasterize_mode == "classic" and eps2d == 0.3
        cols = colors if sh_degree is None else colors[:, : (sh_degree + 1) ** 2]
        proj = project(means[None], quats[None], scales[None], opacities[None], viewmats[None], Ks[None],
                       width, height, near_plane, far_plane)  # fmt: skip
        feats, trans = rasterize_torch(proj, opacities[None], view_colors(cols[None], means[None], viewmats[None]),
                                       width, height)  # fmt: skip
        bg = torch.cat([backgrounds, torch.zeros_like(backgrounds[:, :1])], -1)  # depth gets background 0
        return feats[0] + trans[0, ..., None] * bg[:, None, None], (1 - trans[0])[..., None], {}

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=rasterization))
    for coeffs in (None, 9):
        scene = random_scene(num=30, seed=2, sh_coeffs=coeffs)
        batch = {k: torch.stack([v, v.flip(0)]) for k, v in scene.items()}
        bg = torch.rand(2, 2, 3, dtype=F64)
        ours = render_fn(**batch, width=WIDTH, height=HEIGHT, background=bg, backend="torch")
        rgb, depth, alpha = render_gsplat(**batch, width=WIDTH, height=HEIGHT, near=0.01, far=1e10, background=bg)
        torch.testing.assert_close(rgb, ours.rgb, rtol=0, atol=1e-12)
        torch.testing.assert_close(depth, ours.depth, rtol=0, atol=1e-12)
        torch.testing.assert_close(alpha, ours.alpha, rtol=0, atol=1e-12)
    assert calls[0] == ("RGB+D", None, (2, 3)) and calls[-1] == ("RGB+D", 2, (2, 3)) and len(calls) == 4


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("quats", torch.zeros(5, 3, dtype=F64), "quats"),
        ("opacities", torch.zeros(4, dtype=F64), "opacities"),
        ("colors", torch.zeros(5, 5, 3, dtype=F64), "SH coefficients"),
        ("Ks", torch.zeros(3, 3, 3, dtype=F64), "Ks"),
        ("scales", torch.zeros(5, 3, dtype=torch.float32), "scales"),
    ],
)
def test_bad_inputs_name_the_field(field, value, message):
    scene = random_scene(num=5)
    scene[field] = value
    with pytest.raises(ValueError, match=message):
        render_fn(**scene, width=WIDTH, height=HEIGHT, backend="torch")
    with pytest.raises(ValueError, match="backend"):
        render_fn(**random_scene(num=5), width=WIDTH, height=HEIGHT, backend="cuda")
