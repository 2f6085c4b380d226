"""View-dependent colour from real spherical harmonics, degree 0 to 3, in gsplat's (and Inria's) convention."""

import math

import torch
from torch import Tensor

SH_C0 = 0.28209479177387814  # 1 / (2 sqrt(pi)): the constant band
SH_C1 = 0.4886025119029199  # sqrt(3 / (4 pi))


def sh_degree(num_coeffs: int) -> int:
    """K coefficients per channel -> degree d, where K = (d + 1)²; K must be 1, 4, 9 or 16."""
    degree = math.isqrt(num_coeffs) - 1
    if (degree + 1) ** 2 != num_coeffs or not 0 <= degree <= 3:
        raise ValueError(f"colors: expected 1, 4, 9 or 16 SH coefficients per channel, got {num_coeffs}")
    return degree


def sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis functions at unit directions. dirs (..., 3) -> (..., (degree + 1)²).

    The order and signs are those of gsplat's `spherical_harmonics` (and Inria's `eval_sh`): index 0 is the
    constant band, then (-y, z, -x) for degree 1, and so on.
    """
    x, y, z = dirs.unbind(-1)
    bases = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        bases += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        bases += [
            1.0925484305920792 * x * y,
            -1.0925484305920792 * y * z,
            0.31539156525252005 * (2 * zz - xx - yy),
            -1.0925484305920792 * x * z,
            0.5462742152960396 * (xx - yy),
        ]
    if degree >= 3:
        bases += [
            -0.5900435899266435 * y * (3 * xx - yy),
            2.890611442640554 * x * y * z,
            -0.4570457994644658 * y * (4 * zz - xx - yy),
            0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
            -0.4570457994644658 * x * (4 * zz - xx - yy),
            1.445305721320277 * z * (xx - yy),
            -0.5900435899266435 * x * (xx - 3 * yy),
        ]
    return torch.stack(bases, dim=-1)


def sh_to_rgb(coeffs: Tensor, dirs: Tensor) -> Tensor:
    """Colour seen along `dirs`. coeffs (..., K, 3), dirs (..., 3) any length -> (..., 3).

    As gsplat does (to match Inria's renderer), the SH sum is offset by +0.5 and clamped at 0 from below, so
    degree-0 coefficients c0 give the colour SH_C0 * c0 + 0.5 (RGB -> coefficients: (rgb - 0.5) / SH_C0).
    """
    degree = sh_degree(coeffs.shape[-2])
    # clamp_min: a Gaussian sitting exactly on the camera centre gets a finite (arbitrary) direction.
    unit = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    rgb = (sh_bases(degree, unit)[..., None] * coeffs).sum(-2)  # broadcast: no tiny matmul per Gaussian
    return torch.clamp_min(rgb + 0.5, 0.0)


def rgb_to_sh0(rgb: Tensor) -> Tensor:
    """(..., 3) colours in [0, 1] -> (..., 1, 3) degree-0 SH coefficients that sh_to_rgb maps back to them."""
    return ((rgb - 0.5) / SH_C0)[..., None, :]


def view_colors(colors: Tensor, means: Tensor, viewmats: Tensor) -> Tensor:
    """Per-camera colours of every Gaussian.

    colors (B, G, 3) RGB, used as is, or (B, G, K, 3) SH coefficients evaluated from each camera's centre;
    means (B, G, 3) metres; viewmats (B, C, 4, 4) world -> camera (rigid). Returns (B, C, G, 3).
    """
    num_cams = viewmats.shape[1]
    if colors.dim() == 3:
        return colors[:, None].expand(-1, num_cams, -1, -1)
    rot, trans = viewmats[..., :3, :3], viewmats[..., :3, 3]
    centres = -(rot.transpose(-1, -2) @ trans[..., None]).squeeze(-1)  # (B, C, 3): -Rᵀ t
    dirs = means[:, None] - centres[:, :, None]  # (B, C, G, 3)
    return sh_to_rgb(colors[:, None], dirs)
