"""Adapter to gsplat's CUDA rasterizer (optional extra `cuda`). gsplat is imported here, lazily, and only
when this backend is called: on a CPU path it is never imported (its CUDA build cannot run there anyway).

gsplat from the package index is pure Python: its CUDA extension is a prebuilt `gsplat.csrc` (a source build,
or the cluster image's build step, cluster/Dockerfile) or is compiled on first use into torch's extension
folder (`gsplat/cuda/_backend.py`, which sets `_C` to None when no CUDA toolkit is found). `gsplat_extension`
loads it once per process, under a per-node file lock so that workers sharing a node never run two builds in one
folder (the later ones wait, then load the finished build), and says why when it cannot.
"""

import fcntl
import functools
import importlib.util
import os
import tempfile

import torch
from torch import Tensor

from .sh import sh_degree

BUILD_LOCK = os.path.join(tempfile.gettempdir(), "sqs-gsplat-extension.lock")  # node-local


def gsplat_installed() -> bool:
    """True if a `gsplat` package is installed (without importing it)."""
    return importlib.util.find_spec("gsplat") is not None


@functools.cache
def gsplat_extension() -> str | None:
    """Load gsplat's CUDA extension (building it if gsplat must, one process per node at a time).

    Returns None when it is loaded and gsplat can render, else the reason it cannot (one line). Cached: the
    import, the build and a failure happen at most once per process.
    """
    if not gsplat_installed():
        return "gsplat is not installed (pip install 'sqs[cuda]')"
    with open(BUILD_LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or when the process dies
        try:
            from gsplat.cuda._backend import _C  # noqa: PLC0415 (the import is the build)
        except Exception as exc:  # a failed build raises anything from OSError to RuntimeError
            return f"gsplat's CUDA extension failed to load: {type(exc).__name__}: {str(exc).splitlines()[0]}"
    if _C is None:
        return "gsplat's CUDA extension is not built and no CUDA toolkit was found to build it"
    return None


def render_gsplat(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
    background: Tensor,
    tile_size: int = 16,
) -> tuple[Tensor, Tensor, Tensor]:
    """Render with gsplat.rasterization, one call per sample.

    Inputs as render.render after batching: means (B, G, 3), quats (B, G, 4), scales (B, G, 3), opacities
    (B, G), colors (B, G, 3) or (B, G, K, 3), viewmats (B, C, 4, 4), Ks (B, C, 3, 3), background (B, C, 3).
    Returns rgb (B, C, H, W, 3), depth (B, C, H, W), alpha (B, C, H, W) in this package's convention.
    """
    import gsplat  # noqa: PLC0415 (lazy on purpose: CUDA only)

    degree = None if colors.dim() == 3 else sh_degree(colors.shape[-2])
    rgb, depth, alpha = [], [], []
    for i in range(means.shape[0]):
        # "RGB+D" gives the un-normalised sum of z alpha T as the last channel ("RGB+ED" would divide it
        # by alpha); gsplat gives that channel background 0 itself. SH colours get gsplat's +0.5 and clamp.
        out, alphas, _ = gsplat.rasterization(
            means=means[i],
            quats=quats[i],
            scales=scales[i],
            opacities=opacities[i],
            colors=colors[i],
            viewmats=viewmats[i],
            Ks=Ks[i],
            width=width,
            height=height,
            near_plane=near,
            far_plane=far,
            eps2d=0.3,
            sh_degree=degree,
            tile_size=tile_size,
            backgrounds=background[i],
            render_mode="RGB+D",
            rasterize_mode="classic",
        )  # out (C, H, W, 4), alphas (C, H, W, 1)
        rgb.append(out[..., :3])
        depth.append(out[..., 3])
        alpha.append(alphas[..., 0])
    return torch.stack(rgb), torch.stack(depth), torch.stack(alpha)
