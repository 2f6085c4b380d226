"""SparseBEV's training augmentations for detection, applied to one sample's images, cameras and boxes together.

Two transforms, drawn once per sample and applied alike to every camera of every frame (SparseBEV
`loaders/pipelines/transforms.py`, `RandomTransformImage` and `GlobalRotScaleTransImage`):

- image: resize the source image (H, W) by r ~ U(resize) (SparseBEV R50: 0.38-0.55 of 900 x 1600), crop the
  final size (256 x 704) at a random column and at the bottom, flip left-right with probability 1/2. The
  intrinsics follow: K' = A K with A the pixel map u' = s u - x0 (then u'' = W' - u' when flipped), so every
  pixel keeps its ray. At test time: the smallest resize that covers the final size, centred columns, no flip.
  The draw is made against the camera's source size `source_hw`, as SparseBEV draws it, and applied to the
  image the shards hold through the map ingest used (its resize and crop): a shard that holds SparseBEV's
  test-time crop already passes through the test-time transform unchanged.
  Training reads shards that hold the augmentation's *cover* (`cover_hw`, what ingest is asked for with
  `image_size`): the source's full width and every row any draw's crop reaches, at the largest resize (at most
  the source's 1:1), so every draw is one downsampling of stored pixels (an upsampling only where SparseBEV's
  own draw upsamples the source), and no crop reaches rows the shard lacks. SparseBEV's R50 range on 900 x 1600
  cameras: 374 x 880 (scale 0.55, source rows 220-900); its R101 range: 680 x 1600 (scale 1, rows 220-900). A
  test-time crop of 256 x 704 instead lacks the source rows above 582 px / 0.44 = 318: draws under 0.44 then
  crop a black band of up to 35 rows at the top, and draws over it upsample the crop by up to 1.25. Draws
  under 704 / 1600 = 0.44 are narrower than the crop: as in SparseBEV (PIL's crop), the right-hand columns
  beyond the resized image are zero.
- BEV: rotate about the LiDAR z axis by a ~ U(±rotation) and scale by s ~ U(scale): boxes move with the world
  (centre and velocity -> s R(a) x, sizes x s, yaw + a), and every camera moves with it (cam2lidar' = M cam2lidar,
  M = diag(s, s, s, 1) R(a)), so the images need no change.

Tensors: images (M, h, w, 3) uint8 for M = frames x cameras; intrinsics (M, 3, 3) pixels; cam2lidar (M, 4, 4);
boxes (K, 10) metric code (sqs/model/box_coder.py). The exported Gaussian queries a sample carries for SQS move
with the BEV transform too (`transform_gaussians`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from sqs.data.images import ResizeCrop
from sqs.model.box_coder import LOG_SIZE, VEL, decode_boxes, encode_boxes
from sqs.train.finetune_detection_config import DetectionAugmentConfig


@dataclass(frozen=True)
class ImageTransform:
    """Resize to (new_h, new_w) pixels, crop from column x0 and row y0 to the final size, then maybe flip."""

    new_hw: tuple[int, int]
    crop_xy: tuple[int, int]
    final_hw: tuple[int, int]
    flip: bool


def draw_image_transform(cfg: DetectionAugmentConfig, rng: np.random.Generator | None) -> ImageTransform:
    """SparseBEV's `sample_augmentation`; `rng` None is the test-time transform."""
    (h, w), (fh, fw) = cfg.source_hw, cfg.final_hw
    if rng is None:
        resize, flip = max(fh / h, fw / w), False
    else:
        resize, flip = float(rng.uniform(*cfg.resize)), bool(cfg.flip and rng.integers(2))
    new_w, new_h = int(w * resize), int(h * resize)
    x0 = int(max(0, new_w - fw) / 2) if rng is None else int(rng.uniform(0, max(0, new_w - fw)))
    return ImageTransform((new_h, new_w), (x0, new_h - fh), (fh, fw), flip)


COVER_MARGIN_PX = 6  # source pixels above the highest crop row, for the resampling's support


def _top_source_row(cfg: DetectionAugmentConfig) -> float:
    """The highest source row (pixels from the top) any draw's crop reads: the smallest resize's crop top."""
    (h, w), (fh, _) = cfg.source_hw, cfg.final_hw
    r = cfg.resize[0]
    return max(0.0, (int(h * r) - fh) / r)


def covers(stored_hw: tuple[int, int], cfg: DetectionAugmentConfig) -> bool:
    """Whether an image that ingest stored at `stored_hw` (sqs/data/images.py `ResizeCrop.fit` of the source)
    holds what every draw of `cfg` needs: all the source's columns, the rows from COVER_MARGIN_PX above the
    highest crop row down, at a scale no smaller than the largest resize (or 1, the source's own)."""
    (h, w), (out_h, out_w) = cfg.source_hw, stored_hw
    rc = ResizeCrop.fit(h, w, out_h, out_w)
    full_width = rc.crop_x == 0 and round(w * rc.scale) == out_w
    top = rc.crop_y / rc.scale
    return full_width and top <= _top_source_row(cfg) - COVER_MARGIN_PX and rc.scale >= min(cfg.resize[1], 1.0)


def cover_hw(cfg: DetectionAugmentConfig) -> tuple[int, int]:
    """The smallest (H, W) to ingest at for which `covers` holds: the shard size of a training ingest."""
    (h, w) = cfg.source_hw
    scale = min(cfg.resize[1], 1.0)
    out_w = round(w * scale)
    out_h = math.ceil((h - _top_source_row(cfg) + COVER_MARGIN_PX) * scale)
    while not covers((out_h, out_w), cfg):
        if out_h >= round(h * scale):
            raise ValueError(f"finetune_detection.augment: no stored size covers {cfg}")
        out_h += 1
    return out_h, out_w


def require_cover(stored_hw: tuple[int, int], cfg: DetectionAugmentConfig, where: str) -> None:
    """ValueError, naming `where`, unless the stored images cover the training augmentation (`covers`)."""
    if not covers(tuple(stored_hw), cfg):
        raise ValueError(f"{where}: the shards hold {stored_hw[0]} x {stored_hw[1]} images, which lack source pixels "
                         f"that SparseBEV's augmentation (resize {cfg.resize} of {cfg.source_hw}, crop "
                         f"{cfg.final_hw}) crops; ingest the training split at image_size = {list(cover_hw(cfg))} "
                         f"(sqs/train/detection_augment.py `cover_hw`)")


def transform_images(images: Tensor, intrinsics: Tensor, t: ImageTransform, source_hw: tuple[int, int],
                     stored_from_source: Tensor | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
    """Apply `t` (drawn against a source_hw image) to the stored images and their intrinsics.

    images (M, h, w, 3) uint8, intrinsics (M, 3, 3) of the stored size; stored_from_source (3, 3), the pixel map
    from the source image to the stored one; None is what ingest does (sqs/data/images.py `ResizeCrop.fit`: the
    smallest cover of the stored size, centred columns, the bottom rows). Returns (M, fh, fw, 3) uint8 and the
    intrinsics
    of exactly what was done: the resize to whole pixels (anti-aliased when it shrinks), a crop at whole pixels
    padded with zeros where it leaves the image, then the flip.
    """
    m, h, w, _ = images.shape
    (src_h, src_w), (fh, fw) = source_hw, t.final_hw
    if stored_from_source is None:
        rc = ResizeCrop.fit(src_h, src_w, h, w)
        stored_from_source = torch.tensor([[rc.scale, 0, -rc.crop_x], [0, rc.scale, -rc.crop_y], [0, 0, 1]],
                                          dtype=torch.float64)  # fmt: skip
    stored_from_source = stored_from_source.to(torch.float64)
    # stored pixel -> output pixel before the flip: u' = a u + b, per axis
    source_to_resized = torch.tensor([t.new_hw[1] / src_w, t.new_hw[0] / src_h], dtype=torch.float64)
    a = source_to_resized / stored_from_source.diagonal()[:2]
    b = -source_to_resized * stored_from_source[:2, 2] / stored_from_source.diagonal()[:2] \
        - torch.tensor(t.crop_xy, dtype=torch.float64)
    size = (max(1, round(w * float(a[0]))), max(1, round(h * float(a[1]))))  # (width, height) of the resize
    crop = (-round(float(b[0])), -round(float(b[1])))
    out = np.zeros((m, fh, fw, 3), dtype=np.uint8)
    rows, cols = _overlap(crop[1], fh, size[1]), _overlap(crop[0], fw, size[0])
    shrink = size[0] < w or size[1] < h
    for i, image in enumerate(images.numpy()):
        resized = image if size == (w, h) else cv2.resize(
            image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        out[i, rows[0], cols[0]] = resized[rows[1], cols[1]]
    done = torch.tensor([[size[0] / w, 0.0, -crop[0]], [0.0, size[1] / h, -crop[1]], [0.0, 0.0, 1.0]],
                        dtype=torch.float64)  # fmt: skip
    if t.flip:
        out = out[:, :, ::-1]
        done = torch.tensor([[-1.0, 0.0, fw], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64) @ done
    return torch.from_numpy(np.ascontiguousarray(out)), done.to(intrinsics.dtype) @ intrinsics


def _overlap(start: int, length: int, size: int) -> tuple[slice, slice]:
    """Output and input slices of a window [start, start + length) cut from an axis of `size` pixels."""
    lo, hi = max(0, start), min(size, start + length)
    hi = max(lo, hi)
    return slice(lo - start, hi - start), slice(lo, hi)


def draw_bev_transform(cfg: DetectionAugmentConfig, rng: np.random.Generator) -> tuple[float, float]:
    """(angle rad, scale), SparseBEV's `GlobalRotScaleTransImage` draws."""
    return float(rng.uniform(-cfg.rotation, cfg.rotation)), float(rng.uniform(*cfg.scale))


def bev_matrix(angle: float, scale: float, dtype=torch.float64) -> Tensor:
    """(4, 4): scale x rotation about z, the map from LiDAR points to augmented ones."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[scale * c, -scale * s, 0, 0], [scale * s, scale * c, 0, 0], [0, 0, scale, 0],
                         [0, 0, 0, 1]], dtype=dtype)  # fmt: skip


def transform_bev(boxes: Tensor, cam2lidar: Tensor, angle: float, scale: float) -> tuple[Tensor, Tensor]:
    """Rotate and scale the world: boxes (K, 10) metric code and cam2lidar (M, 4, 4). An unknown (nan) velocity
    stays nan."""
    m = bev_matrix(angle, scale, boxes.dtype)
    centers, sizes, yaws, velocities = decode_boxes(boxes)
    rot = m[:2, :2]
    new_centers = centers @ m[:3, :3].T
    new_velocities = velocities @ rot.T
    out = encode_boxes(new_centers, sizes * scale, yaws + angle, new_velocities)
    out[:, LOG_SIZE] = boxes[:, LOG_SIZE] + math.log(scale)  # exact in log space, where the code keeps sizes
    out[:, VEL] = torch.where(torch.isnan(boxes[:, VEL]).any(-1, keepdim=True), boxes[:, VEL], out[:, VEL])
    return out, m.to(cam2lidar.dtype) @ cam2lidar


def transform_gaussians(pretrained: dict, angle: float, scale: float) -> dict:
    """The exported Gaussian queries (sqs/model/exported_queries.py `sample`: numpy "means" (n, 3) m, "scales"
    (n, 3) m, "quats" (n, 4) w x y z) moved with the world: means -> s R means, scales x s, quats -> q_R q with
    q_R the rotation about z. Their features, what the frozen model saw, stay as they are."""
    out = dict(pretrained)
    m = bev_matrix(angle, scale).numpy()
    out["means"] = (np.asarray(pretrained["means"], np.float64) @ m[:3, :3].T).astype(np.float32)
    out["scales"] = (np.asarray(pretrained["scales"], np.float64) * scale).astype(np.float32)
    w, x, y, z = np.moveaxis(np.asarray(pretrained["quats"], np.float64), -1, 0)
    c, s = math.cos(angle / 2), math.sin(angle / 2)  # q_R = (c, 0, 0, s); the Hamilton product q_R q
    out["quats"] = np.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], -1).astype(np.float32)
    return out


def augment(item: dict, cfg: DetectionAugmentConfig, rng: np.random.Generator | None,
            stored_from_source: Tensor | None = None) -> dict:  # fmt: skip
    """Both transforms on one sample's "images", "intrinsics", "cam2lidar" and "targets"["boxes"]; `rng` None is
    the test-time path (the deterministic resize and crop, no BEV transform); stored_from_source as in
    transform_images. Returns a new dict."""
    out = {k: v for k, v in item.items() if k != "lidar2img"}  # stale once the cameras move; lidar_to_image remakes it
    t = draw_image_transform(cfg, rng)
    intrinsics = torch.as_tensor(item["intrinsics"])
    images, new_intrinsics = transform_images(torch.as_tensor(item["images"]), intrinsics.double(), t,
                                              cfg.source_hw, stored_from_source)  # fmt: skip
    out["images"], out["intrinsics"] = images, new_intrinsics.to(intrinsics.dtype)
    if rng is not None and (cfg.rotation > 0 or cfg.scale != (1.0, 1.0)):
        angle, scale = draw_bev_transform(cfg, rng)
        targets = dict(item["targets"])
        targets["boxes"], out["cam2lidar"] = transform_bev(targets["boxes"].double(), item["cam2lidar"].double(),
                                                           angle, scale)  # fmt: skip
        targets["boxes"] = targets["boxes"].to(item["targets"]["boxes"].dtype)
        out["targets"] = targets
        if "pretrained" in item:
            out["pretrained"] = transform_gaussians(item["pretrained"], angle, scale)
    return out

