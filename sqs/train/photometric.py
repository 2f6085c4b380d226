"""Photometric distortion per camera, GaussianFormer's (`PhotoMetricDistortionMultiViewImage` in
huang-yh/GaussianFormer `dataset/transform_3d.py`), seeded.

    params = draw_params(cfg, np.random.default_rng([seed, epoch, position, camera]))
    image = distort(image_uint8_hwc, params)       # (H, W, 3) float32, 0..255 scale, not clipped

Per camera, in the reference's order, each step with probability `prob` (its `randint(2)`):
  1. brightness: + U(-brightness_delta, brightness_delta);
  2. a coin `contrast_first` decides where the contrast step goes; if first: x U(contrast_range);
  3. to HSV, always (OpenCV's float conversion: V = max, S = (V - min) / (|V| + FLT_EPSILON), H in degrees);
     saturation x U(range);
  4. hue + U(-hue_delta, hue_delta), wrapped into [0, 360);
  5. back to RGB, always; the contrast step here if it was not first;
  6. a random permutation of the three channels.
Nothing is clipped, as in the reference (its values go on to the normalisation). The reference converts to HSV
and back whether or not it draws saturation or hue, and with OpenCV's |V| that round trip is not the identity
where the brightness step left a pixel's brightest channel at or below 0 (it comes back with its channels
reflected about V, or as 0), so this does it always too. The reference works on BGR
images and swaps BGR channels; on RGB images the same colour maps to the same HSV, and a random channel order
is a random channel order, so the distribution is the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from sqs.train.photometric_config import PhotometricConfig

FLT_EPSILON = float(np.finfo(np.float32).eps)  # OpenCV's guard in its float RGB -> HSV
SEED_SALT = 0x9A07  # keeps these draws apart from the flips' (seed, epoch, index) stream


@dataclass(frozen=True)
class DistortionParams:
    """One camera's draw: each value None where its coin said no."""

    brightness: float | None
    contrast_first: bool
    contrast: float | None
    saturation: float | None
    hue: float | None
    permutation: tuple[int, int, int] | None


def draw_params(cfg: PhotometricConfig, rng: np.random.Generator) -> DistortionParams:
    """The reference's draws, in its order (so one generator state gives one distortion)."""
    def coin() -> bool:
        return bool(rng.random() < cfg.prob)

    brightness = rng.uniform(-cfg.brightness_delta, cfg.brightness_delta) if coin() else None
    contrast_first = bool(rng.random() < 0.5)  # the reference's `mode`, a fair coin
    contrast = rng.uniform(*cfg.contrast_range) if contrast_first and coin() else None
    saturation = rng.uniform(*cfg.saturation_range) if coin() else None
    hue = rng.uniform(-cfg.hue_delta, cfg.hue_delta) if coin() else None
    if not contrast_first and coin():
        contrast = rng.uniform(*cfg.contrast_range)
    permutation = tuple(int(i) for i in rng.permutation(3)) if coin() else None
    return DistortionParams(brightness, contrast_first, contrast, saturation, hue, permutation)


def rgb_to_hsv(rgb: Tensor) -> Tensor:
    """(..., 3) float RGB -> (..., 3) H (degrees, [0, 360)), S, V, by OpenCV's float formulas (S divides by
    |V| + FLT_EPSILON, so a pixel whose V is 0 or negative does not come back as it was)."""
    r, g, b = rgb.unbind(-1)
    v, _ = rgb.max(-1)
    spread = v - rgb.min(-1).values
    s = spread / (v.abs() + FLT_EPSILON)
    safe = torch.where(spread != 0, spread, 1.0)
    h = torch.where(v == r, 60 * (g - b) / safe,
                    torch.where(v == g, 120 + 60 * (b - r) / safe, 240 + 60 * (r - g) / safe))
    h = torch.where(spread == 0, 0.0, h)
    return torch.stack((torch.where(h < 0, h + 360, h), s, v), -1)


def hsv_to_rgb(hsv: Tensor) -> Tensor:
    """(..., 3) H (degrees), S, V -> (..., 3) RGB, OpenCV's sector formulas."""
    h, s, v = hsv.unbind(-1)
    h6 = torch.remainder(h, 360.0) / 60.0
    sector = torch.floor(h6).clamp(0, 5)
    f = h6 - sector
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = torch.zeros_like(hsv)
    for i, (rr, gg, bb) in enumerate(table):
        m = (sector == i)[..., None]
        out = torch.where(m, torch.stack((rr, gg, bb), -1), out)
    return out


def distort(image: Tensor, params: DistortionParams) -> Tensor:
    """(H, W, 3) uint8 or float (0..255) RGB -> (H, W, 3) float32 on the 0..255 scale, not clipped."""
    x = image.to(torch.float32)
    if params.brightness is not None:
        x = x + params.brightness
    if params.contrast_first and params.contrast is not None:
        x = x * params.contrast
    h, s, v = rgb_to_hsv(x).unbind(-1)
    if params.saturation is not None:
        s = s * params.saturation
    if params.hue is not None:
        h = h + params.hue
        h = torch.where(h > 360, h - 360, torch.where(h < 0, h + 360, h))
    x = hsv_to_rgb(torch.stack((h, s, v), -1))
    if not params.contrast_first and params.contrast is not None:
        x = x * params.contrast
    if params.permutation is not None:
        x = x[..., list(params.permutation)]
    return x


def distort_cameras(images: Tensor, cfg: PhotometricConfig, seed: int, epoch: int, position: int) -> Tensor:
    """(N, H, W, 3) uint8 cameras of one sample -> (N, H, W, 3) float32 in [0, 1] scale (value / 255, not
    clipped), each camera with its own draw from (seed, epoch, position, camera)."""
    out = []
    for cam in range(images.shape[0]):
        rng = np.random.default_rng([seed, SEED_SALT, epoch, position, cam])
        out.append(distort(images[cam], draw_params(cfg, rng)) / 255.0)
    return torch.stack(out)
