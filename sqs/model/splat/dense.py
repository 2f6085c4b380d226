"""Brute-force rasterizer: every visible Gaussian evaluated at every pixel, plain autograd.

The rules are written out once more, as directly as possible, so that the tiled renderer can be held against
them (tests, bench). Memory is O(pixels x Gaussians) per image: for small scenes only.
"""

import torch
from torch import Tensor

from .project import ALPHA_THRESHOLD, Projection
from .torch_backend import ALPHA_MAX, TRANSMITTANCE_MIN


def _composite_image(means2d, conics, opacities, feats, depths, width, height):
    """One image. means2d (N, 2), conics (N, 3), opacities (N,), feats (N, F), depths (N,) of its visible
    Gaussians -> features (H, W, F) = sum of f alpha T, final transmittance (H, W)."""
    order = torch.argsort(depths.detach(), stable=True)  # front to back
    means2d, conics, opacities, feats = means2d[order], conics[order], opacities[order], feats[order]
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=means2d.dtype, device=means2d.device) + 0.5,
        torch.arange(width, dtype=means2d.dtype, device=means2d.device) + 0.5,
        indexing="ij",
    )
    dx = means2d[:, 0] - xs.reshape(-1, 1)  # (H*W, N)
    dy = means2d[:, 1] - ys.reshape(-1, 1)
    a, b, c = conics.unbind(-1)
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opacities * torch.exp(-sigma), max=ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_THRESHOLD, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        # A pixel stops before the first Gaussian that would take T to <= the minimum; T only falls,
        # so the composited Gaussians are a prefix of the sorted list.
        kept = torch.cumprod(1 - alpha, dim=1) > TRANSMITTANCE_MIN
    factors = torch.where(kept, 1 - alpha, torch.ones_like(alpha))
    trans_after = torch.cumprod(factors, dim=1)
    trans_before = torch.cat([torch.ones_like(trans_after[:, :1]), trans_after[:, :-1]], dim=1)
    weights = torch.where(kept, alpha * trans_before, torch.zeros_like(alpha))
    out = (weights @ feats).reshape(height, width, -1)
    return out, trans_after[:, -1].reshape(height, width)


def rasterize_dense(
    proj: Projection, opacities: Tensor, colors: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor]:
    """Same contract as torch_backend.rasterize_torch: proj (B, C, G), opacities (B, G), colors (B, C, G, 3)
    -> features (B, C, H, W, 4) = sum of (r, g, b, z) alpha T, final transmittance (B, C, H, W)."""
    b, c, g = proj.visible.shape
    feats, trans = [], []
    for i in range(b):
        for j in range(c):
            vis = proj.visible[i, j]
            f = torch.cat([colors[i, j], proj.depths[i, j, :, None]], dim=1)[vis]
            if f.shape[0] == 0:
                feats.append(colors.new_zeros(height, width, f.shape[1]))
                trans.append(colors.new_ones(height, width))
                continue
            out, t = _composite_image(
                proj.means2d[i, j][vis], proj.conics[i, j][vis], opacities[i][vis], f, proj.depths[i, j][vis],
                width, height,
            )  # fmt: skip
            feats.append(out)
            trans.append(t)
    return torch.stack(feats).unflatten(0, (b, c)), torch.stack(trans).unflatten(0, (b, c))
