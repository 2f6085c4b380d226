"""The photometric distortion's configuration (PhotometricConfig); no torch here. The distortion is
sqs/train/photometric.py."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import INCREASING, NON_NEGATIVE, POSITIVE, PROBABILITY


@dataclass(frozen=True)
class PhotometricConfig:
    """GaussianFormer's `PhotoMetricDistortionMultiViewImage` (huang-yh/GaussianFormer `dataset/transform_3d.py`,
    itself mmdet's `PhotoMetricDistortion` per camera), on by `enabled`.

    brightness_delta: a uniform shift in (-delta, delta) of 0..255 pixel values (32).
    contrast_range, saturation_range: uniform factors for the values and the HSV saturation ((0.5, 1.5) both).
    hue_delta: a uniform hue shift in degrees in (-delta, delta) (18).
    prob: each step's probability (the reference's `randint(2)`: 0.5), the channel swap's too.
    """

    enabled: bool = False
    brightness_delta: Annotated[float, NON_NEGATIVE] = 32.0
    contrast_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (0.5, 1.5)
    saturation_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (0.5, 1.5)
    hue_delta: Annotated[float, NON_NEGATIVE] = 18.0
    prob: Annotated[float, PROBABILITY] = 0.5
