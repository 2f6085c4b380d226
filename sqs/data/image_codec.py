"""How shards and frame stores hold camera images: JPEG-coded per camera (the default), or lossless pixels.

JPEG. A camera image whose resize/crop (sqs/data/images.py, ResizeCrop) has scale 1, i.e. only cuts a window
(nuScenes' 1600x900 -> the paper's 864x1600), keeps its source file's bytes and the window's corner: decoding
it and cutting the window gives exactly the pixels ingest would have stored, at the source's size. Any other
image is re-encoded after its resize and crop at `quality` with 4:4:4 chroma (docs/storage.md has the
measurement that chose it: PSNR against the lossless image and the change in one pre-training step's loss).
Decoding is libjpeg-turbo through simplejpeg (sqs/data/images.py, decode_jpeg), with its DCT-domain shrink by
2, 4 or 8 for render targets smaller than the image.

Lossless. The resized and cropped pixels themselves, (H, W, 3) uint8; for tests and for anyone who wants them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import simplejpeg

from sqs.data.images import ResizeCrop, decode_jpeg

JPEG, LOSSLESS = "jpeg", "lossless"
DEFAULT_QUALITY = 90  # chosen by bench/data_scale.py's quality sweep, see docs/storage.md


@dataclass(frozen=True)
class ImageCodec:
    """`kind` JPEG or LOSSLESS; `quality` 1..100 for the images JPEG re-encodes."""

    kind: str = JPEG
    quality: int = DEFAULT_QUALITY

    def __post_init__(self):
        if self.kind not in (JPEG, LOSSLESS):
            raise ValueError(f"image codec must be {JPEG!r} or {LOSSLESS!r}, got {self.kind!r}")
        if not 1 <= int(self.quality) <= 100:
            raise ValueError(f"JPEG quality must be in 1..100, got {self.quality!r}")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "quality": int(self.quality)}

    @classmethod
    def from_dict(cls, d: dict | None) -> "ImageCodec":
        return cls(LOSSLESS) if d is None else cls(d["kind"], d["quality"])


def encode(source: bytes, image: np.ndarray, rc: ResizeCrop, codec: ImageCodec) -> tuple[bytes, tuple[int, int]]:
    """One camera's stored JPEG and the (x, y) corner of the window to cut from it when decoded.

    `source` is the camera's file, `image` (out_h, out_w, 3) uint8 RGB its resized and cropped pixels.
    """
    if rc.scale == 1.0:
        return source, (rc.crop_x, rc.crop_y)
    return simplejpeg.encode_jpeg(np.ascontiguousarray(image), int(codec.quality), "RGB", "444"), (0, 0)


def decode(data: bytes, corner, out_hw: tuple[int, int], min_scale: float = 1.0) -> np.ndarray:
    """A stored JPEG -> (h, w, 3) uint8 RGB: (out_h, out_w) at `min_scale` 1, else libjpeg's 1/2, 1/4 or 1/8
    shrink while it stays >= `min_scale` (sides rounded up, the window's corner and size divided alike).

    A window is returned as a view of the decoded image (not contiguous): stack or copy it.
    """
    image, full_h, _ = decode_jpeg(data, min_scale)
    factor = full_h / image.shape[0] if image.shape[0] else 1.0
    factor = 1 if factor < 1.5 else 2 ** round(np.log2(factor))
    x, y = int(corner[0]) // factor, int(corner[1]) // factor
    h, w = -(-out_hw[0] // factor), -(-out_hw[1] // factor)
    if image.shape[:2] != (h, w):
        if y + h > image.shape[0] or x + w > image.shape[1]:
            raise ValueError(f"stored JPEG is {image.shape[1]}x{image.shape[0]}, too small for the "
                             f"{w}x{h} window at ({x}, {y})")
        image = image[y:y + h, x:x + w]  # a view: the caller's np.stack makes the one copy
    return image
