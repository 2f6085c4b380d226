"""The renderer's public entry: `render` (Gaussians -> RGB, depth and alpha per camera) and its result."""

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from ..precision import full_precision
from .dense import rasterize_dense
from .gsplat_backend import gsplat_extension, render_gsplat
from .project import project
from .sh import sh_degree, view_colors
from .torch_backend import TILE_SIZE, rasterize_torch

BACKENDS = ("auto", "torch", "gsplat", "dense")

log = logging.getLogger("sqs.model.splat")


@dataclass
class RenderOutput:
    """What `render` returns; a leading (B,) appears on each when the inputs had one.

    rgb: (C, H, W, 3) sum of colour * alpha * T, plus T * background.
    depth: (C, H, W) metres, sum of camera z * alpha * T: NOT divided by alpha (divide by alpha.clamp_min(eps)
        for the expected depth, and weigh depth losses by alpha).
    alpha: (C, H, W) accumulated opacity 1 - T.
    """

    rgb: Tensor
    depth: Tensor
    alpha: Tensor


@full_precision
def render(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    background: Tensor | None = None,
    backend: str = "auto",
    tile_size: int | None = None,
) -> RenderOutput:
    """Render 3D Gaussians into pinhole cameras, differentiably (3D Gaussian splatting, gsplat's rules).

    Args:
        means: (G, 3) centres, metres, world frame (this project: the sample's LiDAR frame).
        quats: (G, 4) rotations as quaternions w, x, y, z; need not be normalised.
        scales: (G, 3) standard deviations along the rotated axes, metres; Σ = R S Sᵀ Rᵀ.
        opacities: (G,) in [0, 1].
        colors: (G, 3) RGB (used as is), or (G, K, 3) real spherical-harmonic coefficients, K in
            {1, 4, 9, 16}, evaluated along the ray from each camera's centre, then offset by +0.5 and
            clamped at 0 from below (gsplat's convention: RGB c is the coefficient (c - 0.5) / 0.2820948).
        viewmats: (C, 4, 4) rigid world -> camera transforms; camera frame x right, y down, z forward.
        Ks: (C, 3, 3) pinhole intrinsics in pixels of the (width, height) image.
        width, height: image size in pixels. Pixel (i, j)'s centre is at (j + 0.5, i + 0.5).
        near, far: Gaussians whose camera z is outside [near, far] metres are culled in that camera.
        background: None (black), (3,), (C, 3) or (B, C, 3) colour behind the Gaussians; depth has none.
        backend: "torch" (tiled pure-PyTorch reference, CPU or CUDA), "gsplat" (CUDA, float32, needs the
            `gpu` extra), "auto" (gsplat for float32 CUDA inputs when its CUDA extension loads, else torch
            with one warning line per process) or "dense" (every Gaussian at every pixel; tiny scenes, tests
            only).
        tile_size: tile side in pixels (default: 8 for torch, 16 for gsplat); results do not depend on it.

    Every input may carry a leading batch dimension B (one set of Gaussians and cameras per sample); the
    outputs then carry it too. Rendering runs in float32 (float64 inputs: float64) whatever the autocast
    state; float16 / bfloat16 inputs are cast to float32 and the outputs are float32 (sqs/model/precision.py).

    Rules: EWA projection with the perspective Jacobian, 0.3 px² added to the 2D covariance's diagonal;
    front to back by camera z; alpha = min(0.999, o exp(-½ dᵀ Σ₂D⁻¹ d)), skipped at a pixel where < 1/255;
    a pixel stops before the Gaussian that would bring its transmittance T to <= 1e-4.

    Returns:
        RenderOutput with rgb (C, H, W, 3), depth (C, H, W) metres (sum of z alpha T, not normalised),
        alpha (C, H, W) = 1 - T.
    """
    batched = means.dim() == 3
    if not batched:
        means, quats, scales, opacities, colors, viewmats, Ks = (
            x[None] for x in (means, quats, scales, opacities, colors, viewmats, Ks)
        )
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height)
    num_samples, num_cams = viewmats.shape[:2]
    bg = _background(background, num_samples, num_cams, batched, means)
    name = _choose_backend(backend, means)

    if name == "gsplat":
        rgb, depth, alpha = render_gsplat(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height, near, far, bg,
            tile_size=tile_size or 16,
        )  # fmt: skip
    else:
        proj = project(means, quats, scales, opacities, viewmats, Ks, width, height, near, far)
        cols = view_colors(colors, means, viewmats)
        if name == "torch":
            feats, trans = rasterize_torch(proj, opacities, cols, width, height, tile_size or TILE_SIZE)
        else:
            feats, trans = rasterize_dense(proj, opacities, cols, width, height)
        rgb = feats[..., :3] + trans[..., None] * bg[:, :, None, None, :]
        depth = feats[..., 3]
        alpha = 1.0 - trans

    if not batched:
        rgb, depth, alpha = rgb[0], depth[0], alpha[0]
    return RenderOutput(rgb=rgb, depth=depth, alpha=alpha)


def _choose_backend(backend: str, means: Tensor) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        # Check the device first: gsplat is never imported for CPU tensors.
        if not (means.is_cuda and means.dtype == torch.float32):
            return "torch"
        problem = gsplat_extension()
        if problem is not None:
            _warn_fallback(problem)
            return "torch"
        return "gsplat"
    if backend == "gsplat":
        if not means.is_cuda:
            raise ValueError(f"backend 'gsplat' needs CUDA tensors, got tensors on {means.device}")
        problem = gsplat_extension()
        if problem is not None:
            raise ValueError(f"backend 'gsplat': {problem}")
    return backend


_warned: set[str] = set()


def _warn_fallback(problem: str) -> None:
    if problem not in _warned:
        _warned.add(problem)
        log.warning("renderer backend 'auto': %s; rendering with the torch backend", problem)


def _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height) -> None:
    """Shapes after batching: means (B, G, 3) and so on; raises ValueError naming the bad input."""
    if means.dim() != 3 or means.shape[-1] != 3:
        raise ValueError(f"means: expected (G, 3) or (B, G, 3), got {tuple(means.shape)}")
    if not means.is_floating_point():
        raise ValueError(f"means: expected a floating-point tensor, got {means.dtype}")
    b, g = means.shape[:2]
    expected = {"quats": (b, g, 4), "scales": (b, g, 3), "opacities": (b, g)}
    for name, tensor in (("quats", quats), ("scales", scales), ("opacities", opacities)):
        if tuple(tensor.shape) != expected[name]:
            raise ValueError(f"{name}: expected {expected[name]} to match means {tuple(means.shape)}, "
                             f"got {tuple(tensor.shape)}")  # fmt: skip
    if colors.dim() == 3 and tuple(colors.shape) == (b, g, 3):
        pass
    elif colors.dim() == 4 and tuple(colors.shape[:2]) == (b, g) and colors.shape[3] == 3:
        sh_degree(colors.shape[2])  # raises on a K that is not 1, 4, 9 or 16
    else:
        raise ValueError(f"colors: expected ({b}, {g}, 3) RGB or ({b}, {g}, K, 3) SH coefficients "
                         f"(batch dim only if means has one), got {tuple(colors.shape)}")  # fmt: skip
    if viewmats.dim() != 4 or viewmats.shape[0] != b or viewmats.shape[2:] != (4, 4):
        raise ValueError(f"viewmats: expected (C, 4, 4) or (B, C, 4, 4) with B = {b}, got {tuple(viewmats.shape)}")
    if tuple(Ks.shape) != (*viewmats.shape[:2], 3, 3):
        raise ValueError(f"Ks: expected {(*viewmats.shape[:2], 3, 3)} to match viewmats, got {tuple(Ks.shape)}")
    for name, tensor in (("quats", quats), ("scales", scales), ("opacities", opacities), ("colors", colors),
                         ("viewmats", viewmats), ("Ks", Ks)):  # fmt: skip
        if tensor.device != means.device or tensor.dtype != means.dtype:
            raise ValueError(f"{name}: expected {means.dtype} on {means.device} like means, "
                             f"got {tensor.dtype} on {tensor.device}")  # fmt: skip
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width, height: expected positive pixel counts, got {width} x {height}")


def _background(background, num_samples, num_cams, batched, like) -> Tensor:
    """None, (3,), (C, 3) or (B, C, 3) -> (B, C, 3)."""
    if background is None:
        return like.new_zeros(num_samples, num_cams, 3)
    bg = torch.as_tensor(background, dtype=like.dtype, device=like.device)
    if bg.dim() == 3 and not batched:
        raise ValueError(f"background: a (B, C, 3) background needs batched inputs, got {tuple(bg.shape)}")
    try:
        return torch.broadcast_to(bg, (num_samples, num_cams, 3))
    except RuntimeError:
        raise ValueError(f"background: expected (3,), (C, 3) or (B, C, 3) with C = {num_cams}, "
                         f"got {tuple(bg.shape)}") from None  # fmt: skip
