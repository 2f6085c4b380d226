"""Pictures of samples: camera images beside their LiDAR depth, for people to look at."""

from __future__ import annotations

import cv2
import numpy as np


def colorize_depth(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB, near red to far blue (turbo); 0 (no return) stays black."""
    scaled = np.clip(depth / max_depth, 0.0, 1.0)
    rgb = cv2.applyColorMap((255 * (1.0 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where((depth > 0)[..., None], rgb, 0).astype(np.uint8)


def overlay_depth(image: np.ndarray, depth: np.ndarray, max_depth: float = 50.0, dilate: int = 1) -> np.ndarray:
    """The image (H, W, 3) uint8 with each LiDAR return painted in its depth colour (`dilate` px wide)."""
    hit = depth > 0
    colour = colorize_depth(depth, max_depth)
    if dilate > 1:
        kernel = np.ones((dilate, dilate), np.uint8)
        colour = cv2.dilate(colour, kernel)
        hit = cv2.dilate(hit.astype(np.uint8), kernel).astype(bool)
    out = image.copy()
    out[hit] = colour[hit]
    return out


def camera_sheet(images: np.ndarray, depth: np.ndarray, cameras: list[str] | None = None,
                 max_depth: float = 50.0) -> np.ndarray:
    """(N, H, W, 3) images and (N, H, W) depth -> one RGB picture: a row per camera, image | image + LiDAR."""
    rows = []
    for i in range(len(images)):
        row = np.concatenate([images[i], overlay_depth(images[i], depth[i], max_depth, dilate=2)], axis=1)
        if cameras:
            cv2.putText(row, cameras[i], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    return np.concatenate(rows, axis=0)


def write_png(path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 picture (OpenCV writes BGR)."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: could not write the PNG")
