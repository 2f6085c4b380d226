"""SparseBEV's detection augmentations keep images, cameras and boxes consistent, in every frame."""

import math

import numpy as np
import pytest
import torch

from sqs.model.box_coder import decode_boxes, encode_boxes
from sqs.model.deformable import lidar_to_image
from sqs.train.detection_augment import augment, draw_image_transform, transform_bev
from sqs.train.finetune_detection_config import DetectionAugmentConfig

SOURCE_HW, STORED_HW, FINAL_HW = (90, 160), (45, 80), (24, 64)  # a tenth of nuScenes and SparseBEV's sizes
CFG = DetectionAugmentConfig(enabled=True, resize=(0.38, 0.55), source_hw=SOURCE_HW, final_hw=FINAL_HW)


def cameras(frames: int = 2):
    """Two cameras per frame (forward, left) at the ego's place in each frame, which drives forward 2 m/frame:
    intrinsics (M, 3, 3) for the stored size, cam2lidar (M, 4, 4), M = frames x 2, frame-major."""
    f = 40.0 * STORED_HW[1] / 80
    K = torch.tensor([[f, 0, STORED_HW[1] / 2], [0, f, STORED_HW[0] / 2], [0, 0, 1.0]], dtype=torch.float64)
    forward = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    left = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)
    intrinsics, cam2lidar = [], []
    for t in range(frames):
        for rot in (forward, left):
            pose = torch.eye(4, dtype=torch.float64)
            pose[:3, :3], pose[0, 3] = rot, -2.0 * t
            intrinsics.append(K)
            cam2lidar.append(pose)
    return torch.stack(intrinsics), torch.stack(cam2lidar)


def box_corners(code: torch.Tensor) -> torch.Tensor:
    """(K, 10) metric code -> (K, 8, 3) corners."""
    centers, sizes, yaws, _ = decode_boxes(code)
    signs = torch.tensor([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=code.dtype)
    local = signs * torch.stack([sizes[:, 1], sizes[:, 0], sizes[:, 2]], -1)[:, None]  # (l, w, h) on x, y, z
    c, s = yaws.cos()[:, None], yaws.sin()[:, None]
    x, y = c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]
    return centers[:, None] + torch.stack([x, y, local[..., 2]], -1)


def project(points, intrinsics, cam2lidar):
    """(P, 3) -> (M, P, 2) pixels and (M, P) depth."""
    lidar2img = lidar_to_image(intrinsics[None], cam2lidar[None])[0]
    cam = torch.einsum("mij,pj->mpi", lidar2img[..., :3], points) + lidar2img[:, None, :, 3]
    return cam[..., :2] / cam[..., 2:], cam[..., 2]


BOXES = encode_boxes(torch.tensor([[12.0, 1.0, 0.0], [3.0, 9.0, 0.5]], dtype=torch.float64),
                     torch.tensor([[2.0, 4.5, 1.6], [0.8, 0.8, 1.8]], dtype=torch.float64),
                     torch.tensor([0.4, -1.2], dtype=torch.float64),
                     torch.tensor([[3.0, -1.0], [float("nan")] * 2], dtype=torch.float64))  # fmt: skip


@pytest.mark.parametrize("seed", range(6))
def test_a_box_corner_lands_where_the_augmented_cameras_see_the_augmented_box(seed):
    intrinsics, cam2lidar = cameras()
    item = {"images": torch.zeros(4, *STORED_HW, 3, dtype=torch.uint8), "intrinsics": intrinsics,
            "cam2lidar": cam2lidar, "targets": {"labels": torch.tensor([0, 8]), "boxes": BOXES}}  # fmt: skip
    rng = np.random.default_rng(seed)
    t = draw_image_transform(CFG, np.random.default_rng(seed))
    out = augment(item, CFG, rng)
    assert out["images"].shape == (4, *FINAL_HW, 3)
    before, depth = project(box_corners(BOXES).reshape(-1, 3), intrinsics, cam2lidar)
    after, depth_after = project(box_corners(out["targets"]["boxes"]).reshape(-1, 3), out["intrinsics"],
                                 out["cam2lidar"])  # fmt: skip
    # the image transform alone, on the original pixels: scale to the resized size, crop, maybe flip
    sx, sy = t.new_hw[1] / STORED_HW[1], t.new_hw[0] / STORED_HW[0]
    u, v = before[..., 0] * sx - t.crop_xy[0], before[..., 1] * sy - t.crop_xy[1]
    if t.flip:
        u = FINAL_HW[1] - u
    front = depth > 0.1
    torch.testing.assert_close(after[front], torch.stack([u, v], -1)[front], atol=1e-6, rtol=1e-9)
    # the BEV scale is seen as a depth scale, nothing else
    ratio = depth_after[front] / depth[front]
    assert torch.allclose(ratio, ratio[0].expand_as(ratio)) and 0.95 <= ratio[0] <= 1.05


def test_image_content_follows_the_intrinsics():
    intrinsics, cam2lidar = cameras(1)
    images = torch.zeros(2, *STORED_HW, 3, dtype=torch.uint8)
    images[:, 20:24, 60:64] = 255  # a bright square, pixels [60, 64) x [20, 24)
    item = {"images": images, "intrinsics": intrinsics, "cam2lidar": cam2lidar,
            "targets": {"labels": torch.zeros(0, dtype=torch.long), "boxes": BOXES[:0]}}  # fmt: skip
    for seed in range(8):
        t = draw_image_transform(CFG, np.random.default_rng(seed))
        out = augment(item, CFG, np.random.default_rng(seed))
        # the square's centre, (62, 22), through the pixel map the intrinsics got: K' K^-1
        a = out["intrinsics"][0] @ torch.linalg.inv(intrinsics[0])
        u, v, _ = (a @ torch.tensor([62.0, 22.0, 1.0], dtype=torch.float64)).tolist()
        image = out["images"][0, ..., 0].float()
        if not (2 <= u < FINAL_HW[1] - 2 and 2 <= v < FINAL_HW[0] - 2):
            continue  # cropped away in this draw
        ys, xs = torch.nonzero(image > 128, as_tuple=True)
        assert abs((xs.float() + 0.5).mean() - u) < 0.6 and abs((ys.float() + 0.5).mean() - v) < 0.6, (seed, t)


def test_test_time_transform_is_the_centred_cover_and_bev_keeps_nan_velocities():
    t = draw_image_transform(CFG, None)
    # the smallest cover: max(24 / 90, 64 / 160) = 0.4 -> 36 x 64, the bottom 24 rows, all 64 columns
    assert t.new_hw == (36, 64) and t.crop_xy == (0, 12) and not t.flip
    boxes, cams = transform_bev(BOXES, torch.eye(4, dtype=torch.float64)[None], math.pi / 2, 2.0)
    centers, sizes, yaws, vel = decode_boxes(boxes)
    torch.testing.assert_close(centers[0], torch.tensor([-2.0, 24.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(sizes[0], torch.tensor([4.0, 9.0, 3.2], dtype=torch.float64))
    torch.testing.assert_close(vel[0], torch.tensor([2.0, 6.0], dtype=torch.float64))
    assert torch.isnan(vel[1]).all() and abs(yaws[0] - (0.4 + math.pi / 2)) < 1e-9


def test_a_shard_holding_the_test_time_crop_passes_through_the_test_time_transform():
    from sqs.data.images import ResizeCrop
    from sqs.train.detection_augment import transform_images

    rc = ResizeCrop.fit(900, 1600, 256, 704)  # what ingest stores: scale 0.44, the bottom 256 rows
    stored_from_source = torch.tensor([[rc.scale, 0, -rc.crop_x], [0, rc.scale, -rc.crop_y], [0, 0, 1.0]],
                                      dtype=torch.float64)  # fmt: skip
    cfg = DetectionAugmentConfig(enabled=True)
    images = torch.randint(0, 256, (1, 256, 704, 3), dtype=torch.uint8)
    K = torch.tensor([[[560.0, 0, 352], [0, 560, 100], [0, 0, 1]]], dtype=torch.float64)
    for given in (stored_from_source, None):  # None: ingest's own resize and crop
        out, K2 = transform_images(images, K, draw_image_transform(cfg, None), cfg.source_hw, given)
        assert torch.equal(out, images) and torch.equal(K2, K)


def test_exported_gaussians_move_with_the_world():
    from sqs.train.detection_augment import bev_matrix, transform_gaussians

    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    g = {"means": rng.normal(size=(5, 3)).astype(np.float32), "scales": np.abs(rng.normal(size=(5, 3))),
         "quats": q, "feats": np.ones((5, 8))}  # fmt: skip
    out = transform_gaussians(g, 0.3, 1.05)
    m = bev_matrix(0.3, 1.05).numpy()
    np.testing.assert_allclose(out["means"], g["means"] @ m[:3, :3].T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["scales"], g["scales"] * 1.05, rtol=1e-6)

    def rotation(q):  # (w, x, y, z) -> 3 x 3
        w, x, y, z = q
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip

    for before, after in zip(q, out["quats"]):  # each Gaussian's axes rotate with the world about z
        np.testing.assert_allclose(rotation(after), m[:3, :3] / 1.05 @ rotation(before), atol=1e-6)
    assert out["feats"] is g["feats"]
