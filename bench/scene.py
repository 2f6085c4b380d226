"""Synthetic driving scene for the renderer benchmarks: Gaussians in a nuScenes-like volume, six ring cameras."""

import math

import torch

# nuScenes-like rig: camera yaw (degrees, 0 = forward along +x, counter-clockwise) and focal length at 1600 px.
RING = [("FRONT", 0.0, 1266.0), ("FRONT_RIGHT", -55.0, 1260.0), ("FRONT_LEFT", 55.0, 1257.0),
        ("BACK", 180.0, 809.0), ("BACK_LEFT", 110.0, 1256.0), ("BACK_RIGHT", -110.0, 1259.0)]  # fmt: skip
PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)  # x0, y0, z0, x1, y1, z1 metres (LiDAR frame)


def ring_cameras(width: int, height: int, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(6, 4, 4) world -> camera viewmats and (6, 3, 3) intrinsics for a (width, height) image.

    The 1600 x 900 nuScenes image is resized by width / 1600 and cropped at the top to `height` rows
    (BEVDet-style), so the horizon sits in the upper part of the image; cameras 1.5 m above the ground
    (z = -0.3 in a LiDAR frame 1.8 m up), 0.8 m from the rig centre, looking level.
    """
    scale = width / 1600.0
    crop_top = 900.0 * scale - height
    views, Ks = [], []
    for _, yaw_deg, focal in RING:
        yaw = math.radians(yaw_deg)
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=torch.float64)
        down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        rot = torch.stack([right, down, fwd])  # rows: camera axes in the world frame
        centre = 0.8 * fwd + torch.tensor([0.0, 0.0, -0.3], dtype=torch.float64)
        view = torch.eye(4, dtype=torch.float64)
        view[:3, :3], view[:3, 3] = rot, -rot @ centre
        views.append(view)
        f = focal * scale
        Ks.append(torch.tensor([[f, 0.0, 800.0 * scale], [0.0, f, 450.0 * scale - crop_top], [0.0, 0.0, 1.0]]))
    return torch.stack(views).to(dtype), torch.stack(Ks).to(dtype)


def driving_scene(
    num_gaussians: int = 25_600, scale_range=(0.1, 0.5), pc_range=PC_RANGE, seed: int = 0, dtype=torch.float32
) -> dict:
    """Gaussians uniform in pc_range (as GaussianFormer-style decoders start), random rotations, scales
    uniform in scale_range metres per axis, opacities uniform in [0.05, 0.95], RGB colours."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    means = lo + (hi - lo) * torch.rand(num_gaussians, 3, generator=gen)
    quats = torch.randn(num_gaussians, 4, generator=gen)
    s0, s1 = scale_range
    scales = s0 + (s1 - s0) * torch.rand(num_gaussians, 3, generator=gen)
    opacities = 0.05 + 0.9 * torch.rand(num_gaussians, generator=gen)
    colors = torch.rand(num_gaussians, 3, generator=gen)
    out = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors)
    return {k: v.to(dtype) for k, v in out.items()}
