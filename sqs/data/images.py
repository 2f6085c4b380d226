"""Camera images: checked JPEG decoding at reduced size, and the resize-then-crop that every camera gets.

Pixel coordinates are continuous with pixel (i, j) covering [i, i+1) x [j, j+1) (centre at +0.5), the renderer's
convention; a resize by s then maps u to s*u exactly, the way cv2.resize and libjpeg's DCT scaling sample.

Camera files come from elsewhere, so decoding refuses rather than repairs: a frame header outside
1..MAX_SIDE pixels (or not the size the tables give) is refused before anything is allocated, and libjpeg-turbo's
corrupt-data warnings (a truncated or damaged entropy-coded stream) are errors. Every refusal is a ValueError
with its reason, which ingest quarantines (sqs/data/ingest.py, convert_sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg


@dataclass(frozen=True)
class ResizeCrop:
    """Scale the image by `scale`, then cut the (out_h, out_w) window whose top-left corner is (crop_x, crop_y)."""

    scale: float
    crop_x: int
    crop_y: int
    out_h: int
    out_w: int

    @classmethod
    def fit(cls, in_h: int, in_w: int, out_h: int, out_w: int) -> "ResizeCrop":
        """The smallest scale that covers the output, centred horizontally and keeping the bottom rows (the road),
        as BEVDet-style pipelines crop: 1600x900 -> 704x256 scales by 0.44 and drops the top 140 rows."""
        scale = max(out_h / in_h, out_w / in_w)
        new_h, new_w = round(in_h * scale), round(in_w * scale)
        return cls(scale, (new_w - out_w) // 2, new_h - out_h, out_h, out_w)

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """(3, 3) intrinsics of the original image -> those of the output image."""
        K = np.asarray(K, dtype=np.float64).copy()
        K[:2] *= self.scale
        K[0, 2] -= self.crop_x
        K[1, 2] -= self.crop_y
        return K

    def to_dict(self) -> dict:
        return {"scale": self.scale, "crop_x": self.crop_x, "crop_y": self.crop_y,
                "out_h": self.out_h, "out_w": self.out_w}


MAX_SIDE = 16384  # pixels: the largest height or width decoded; 16384^2 RGB is 768 MiB


def jpeg_size(data: bytes, expected: tuple[int, int] | None = None) -> tuple[int, int]:
    """(height, width) from a JPEG's frame header, without decoding; ValueError unless 0 < each <= MAX_SIDE.

    `expected` (h, w), where the caller knows it (the camera's calibration in the dataset's tables), must match.
    """
    h, w = _frame_size(data)
    if not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE):
        raise ValueError(f"JPEG frame header says {w}x{h}; each side must be in 1..{MAX_SIDE}")
    if expected is not None and (h, w) != tuple(expected):
        raise ValueError(f"image is {w}x{h}, the tables say {expected[1]}x{expected[0]}")
    return h, w


def _frame_size(data: bytes) -> tuple[int, int]:
    """The first start-of-frame marker's (height, width), walking the marker segments before it."""
    if not data:
        raise ValueError("empty JPEG file")
    if data[:2] != b"\xff\xd8":
        raise ValueError("corrupt JPEG (no start-of-image marker)")
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            raise ValueError(f"corrupt JPEG marker stream at byte {i}")
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        i += 2 + length
    raise ValueError("truncated JPEG (no frame header)")


def reduction(full_h: int, full_w: int, min_scale: float) -> int:
    """The DCT-domain shrink (1, 2, 4 or 8) libjpeg applies while 1/factor stays >= `min_scale`.

    Decoded sides are then ceil(full / factor) and a pixel's position scales by exactly 1/factor. libjpeg-turbo
    also offers n/8 scalings; asking for ceil(full / factor) pixels lands on 1/factor, not a smaller n/8, only
    when a side is at least 8 pixels (each n/8 step then loses at least one pixel), so tinier images decode whole.
    """
    factor = 1
    if max(full_h, full_w) >= 8:
        while factor < 8 and 1.0 / (factor * 2) >= min_scale:
            factor *= 2
    return factor


def decode_jpeg(data: bytes, min_scale: float = 1.0,
                expected: tuple[int, int] | None = None) -> tuple[np.ndarray, int, int]:
    """Decode to RGB uint8 (h, w, 3), letting libjpeg shrink by 2, 4 or 8 while it stays >= `min_scale` of full size.

    Returns (image, full_height, full_width). The header is checked before anything is decoded or allocated (see
    `jpeg_size`; `expected` is the (h, w) the caller's tables give). libjpeg-turbo (through simplejpeg) decodes
    with its defaults, the accurate integer DCT and smooth chroma upsampling, as cv2.imdecode did (same pixels),
    and in strict mode: a corrupt or truncated entropy-coded stream, which libjpeg would otherwise pad with grey
    and only warn about, is a ValueError.
    """
    full_h, full_w = jpeg_size(data, expected)
    if b"\xff\xd9" not in data[-64:]:
        raise ValueError("truncated JPEG (no end-of-image marker)")
    factor = reduction(full_h, full_w, min_scale)
    size = (math.ceil(full_h / factor), math.ceil(full_w / factor))
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(data, min_height=size[0], min_width=size[1], strict=True)
    except ValueError as e:
        raise ValueError(f"corrupt JPEG header (libjpeg-turbo: {e})") from None
    # libjpeg's own reading of the header must agree with the one checked above: it sizes the buffer it fills
    if (h, w) != size:
        raise ValueError(f"corrupt JPEG (libjpeg would decode {w}x{h}, the frame header says {full_w}x{full_h})")
    try:
        image = simplejpeg.decode_jpeg(data, "RGB", min_height=size[0], min_width=size[1], strict=True)
    except ValueError as e:
        raise ValueError(f"corrupt JPEG (libjpeg-turbo: {e})") from None
    return image, full_h, full_w


def resize_crop(image: np.ndarray, full_h: int, full_w: int, rc: ResizeCrop) -> np.ndarray:
    """Apply `rc` (defined on the full-size image) to `image`, which may be a reduced decode of it.

    One bilinear warp maps output pixel centres onto the decoded image. libjpeg's reduced decode has already
    done any large, anti-aliased shrink, so what is left is a factor in (0.5, 1], where bilinear does not alias.
    """
    s = rc.scale * full_w / image.shape[1]  # the decoded image's scale to the output
    if s == 1.0 and rc.crop_x == 0 and rc.crop_y == 0 and image.shape[:2] == (rc.out_h, rc.out_w):
        return np.ascontiguousarray(image)
    # cv2 addresses pixel centres at integers: src = (dst + crop + 0.5) / s - 0.5
    inverse = np.array([[1 / s, 0, (rc.crop_x + 0.5) / s - 0.5], [0, 1 / s, (rc.crop_y + 0.5) / s - 0.5]])
    return cv2.warpAffine(image, inverse, (rc.out_w, rc.out_h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)
