"""EWA projection of 3D Gaussians into pinhole cameras (the 3DGS / gsplat rules).

Every (sample, camera, Gaussian) triple is projected densely: with a few cameras and tens of thousands of
Gaussians this is a few hundred thousand rows of 3x3 algebra, cheap next to rasterization, and plain autograd
differentiates it. Culled rows still hold finite numbers (their denominators are replaced *before* dividing),
so they never leak NaN gradients into the visible ones.
"""

from dataclasses import dataclass

import torch
from torch import Tensor

# gsplat's constants (cuda/include/Common.h and the projection kernel).
ALPHA_THRESHOLD = 1.0 / 255.0  # a Gaussian fainter than this at a pixel is skipped there
MAX_EXTENT_SIGMA = 3.33  # the bounding box never reaches further than 3.33 standard deviations
FOV_CLAMP_MARGIN = 0.3  # the Jacobian is evaluated no further than 30% of the half-FOV outside the image


@dataclass
class Projection:
    """Gaussians projected into every camera; leading dims (B, C, G) = samples, cameras, Gaussians.

    means2d: (B, C, G, 2) pixels, x right, y down; pixel (i, j)'s centre is at (j + 0.5, i + 0.5).
    conics: (B, C, G, 3) (a, b, c) of the inverse 2D covariance [[a, b], [b, c]] in 1/pixels².
    depths: (B, C, G) camera-space z in metres.
    radii: (B, C, G, 2) int64 half-sizes in pixels of the box that holds every pixel where the Gaussian's
        alpha can reach ALPHA_THRESHOLD; (0, 0) where culled.
    visible: (B, C, G) bool, False where culled (outside (near, far), degenerate, too faint, or off-image).
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    visible: Tensor


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """(..., 4) quaternions w, x, y, z (any norm but zero) -> (..., 3, 3) rotation matrices."""
    # clamp_min keeps an all-zero quaternion finite (it becomes the zero matrix) instead of NaN.
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


def covariance_3d(quats: Tensor, scales: Tensor) -> Tensor:
    """Σ = R S Sᵀ Rᵀ. quats (..., 4) w, x, y, z; scales (..., 3) metres -> (..., 3, 3) metres²."""
    rs = quat_to_rotmat(quats) * scales[..., None, :]  # R S: column j of R scaled by s_j
    # Σ_ij = sum_k (RS)_ik (RS)_jk, broadcast rather than one tiny matmul per Gaussian (slow on CPU).
    return (rs[..., :, None, :] * rs[..., None, :, :]).sum(-1)


def project(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near: float = 0.01,
    far: float = 1e10,
    eps2d: float = 0.3,
) -> Projection:
    """Project Gaussians into cameras with the EWA approximation, as gsplat's fused 3DGS projection does.

    means (B, G, 3) metres, world frame; quats (B, G, 4) w, x, y, z; scales (B, G, 3) metres;
    opacities (B, G) in [0, 1]; viewmats (B, C, 4, 4) world -> camera (x right, y down, z forward);
    Ks (B, C, 3, 3) pinhole intrinsics in pixels. eps2d (pixels²) is added to the 2D covariance's diagonal,
    so that every Gaussian covers at least about a pixel.
    """
    rot_cw = viewmats[..., :3, :3]  # (B, C, 3, 3)
    t_cw = viewmats[..., :3, 3]  # (B, C, 3)
    mean_c = torch.einsum("bcij,bgj->bcgi", rot_cw, means) + t_cw[:, :, None, :]  # (B, C, G, 3)
    cov_w = covariance_3d(quats, scales)  # (B, G, 3, 3)
    # R Σ Rᵀ as two einsums: each is a few large matrix products, not one tiny one per (camera, Gaussian).
    cov_c = torch.einsum("bcij,bgjk->bcgik", rot_cw, cov_w)
    cov_c = torch.einsum("bcgik,bclk->bcgil", cov_c, rot_cw)  # (B, C, G, 3, 3)

    x, y, z = mean_c.unbind(-1)
    in_range = (z >= near) & (z <= far)
    z = torch.where(in_range, z, torch.ones_like(z))  # culled rows divide by 1, not by ~0

    fx, fy = Ks[..., 0, 0, None], Ks[..., 1, 1, None]  # (B, C, 1)
    cx, cy = Ks[..., 0, 2, None], Ks[..., 1, 2, None]
    # As in gsplat and Inria, the Jacobian of a Gaussian far outside the field of view is evaluated at a
    # clamped ray (30% of the half-FOV beyond the image edge): the affine approximation would otherwise give
    # huge, skewed footprints for centres far to the side.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_x_lo, lim_x_hi = -(cx / fx + FOV_CLAMP_MARGIN * tan_x), (width - cx) / fx + FOV_CLAMP_MARGIN * tan_x
    lim_y_lo, lim_y_hi = -(cy / fy + FOV_CLAMP_MARGIN * tan_y), (height - cy) / fy + FOV_CLAMP_MARGIN * tan_y
    tx = z * torch.minimum(torch.maximum(x / z, lim_x_lo), lim_x_hi)
    ty = z * torch.minimum(torch.maximum(y / z, lim_y_lo), lim_y_hi)
    # cov2d = J Σc Jᵀ with the pinhole Jacobian J = [[j00, 0, j02], [0, j11, j12]], written out.
    j00, j02 = fx / z, -fx * tx / (z * z)
    j11, j12 = fy / z, -fy * ty / (z * z)
    s00, s01, s02, _, s11, s12, _, _, s22 = cov_c.flatten(-2).unbind(-1)
    cov_a = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22 + eps2d  # pixels²
    cov_b = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22
    cov_c2 = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22 + eps2d
    det = cov_a * cov_c2 - cov_b * cov_b
    ok_det = det > 0
    det = torch.where(ok_det, det, torch.ones_like(det))
    conics = torch.stack([cov_c2 / det, -cov_b / det, cov_a / det], dim=-1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], dim=-1)

    with torch.no_grad():
        # Opacity-aware box (gsplat, after arXiv 2402.00525): outside sqrt(2 ln(o / threshold)) standard
        # deviations the Gaussian's alpha is below the threshold, so the box holds every pixel it can touch.
        opa = opacities[:, None, :].expand_as(z)
        bright = opa >= ALPHA_THRESHOLD
        extent = torch.sqrt(2 * torch.log(opa.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD))
        extent = extent.clamp(max=MAX_EXTENT_SIGMA)
        rad_x = torch.ceil(extent * cov_a.clamp_min(0).sqrt())
        rad_y = torch.ceil(extent * cov_c2.clamp_min(0).sqrt())
        mx, my = means2d.unbind(-1)
        on_image = (mx + rad_x > 0) & (mx - rad_x < width) & (my + rad_y > 0) & (my - rad_y < height)
        visible = in_range & ok_det & bright & ((rad_x > 0) | (rad_y > 0)) & on_image
        radii = torch.stack([rad_x, rad_y], dim=-1).nan_to_num(0).long() * visible[..., None]

    return Projection(means2d=means2d, conics=conics, depths=mean_c[..., 2], radii=radii, visible=visible)
