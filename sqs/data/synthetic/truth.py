"""Ground truth for a written synthetic dataset: rebuild a keyframe's scene and ray-cast exact camera depth.

A dataset written by `write_dataset` records its parameters in `<root>/sqs_synth.json`; tokens are derived from
(seed, scene, keyframe), so a sample token leads back to the scene that made it, and the scene is rebuilt exactly.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from sqs.data.synthetic.dataset import PARAMS_FILE, sample_token
from sqs.data.synthetic.scene import SyntheticScene


@lru_cache(maxsize=8)
def _params(root: str) -> dict:
    path = Path(root) / PARAMS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a dataset written by sqs.data.synthetic.write_dataset")
    with open(path) as f:
        return json.load(f)


@lru_cache(maxsize=2)  # a scene holds its cameras' ray grids, ~140 MB at 1600 x 900
def _scene(seed: int, index: int, samples: int, image_size: tuple[int, int], world: str) -> SyntheticScene:
    return SyntheticScene(seed, index, samples, image_size, world)


def load_scene(root: str | os.PathLike, sample: str) -> tuple[SyntheticScene, int]:
    """(the scene, keyframe index) that produced sample token `sample` of the dataset at `root`."""
    p = _params(str(Path(root).resolve()))
    for index in range(p["scenes"]):
        for k in range(p["samples_per_scene"]):
            if sample_token(p["seed"], index, k) == sample:
                world = p.get("world", "classic")  # written only when not classic
                return _scene(p["seed"], index, p["samples_per_scene"], tuple(p["image_size"]), world), k
    raise KeyError(f"{root}: sample token {sample!r} is not one of this synthetic dataset's keyframes")


def _camera(scene: SyntheticScene, channel: str, intrinsics, image_size):
    sensor = scene.rig.get(channel)
    if sensor is None or sensor.intrinsics is None:
        raise KeyError(f"{channel!r} is not a camera of the synthetic rig")
    K = sensor.intrinsics if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
    height, width = sensor.image_size if image_size is None else image_size
    return K, int(height), int(width)


def raycast_depth(root: str | os.PathLike, sample: str, channel: str, intrinsics=None,
                  image_size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 exact camera-space depth z (metres) of `channel` at keyframe `sample`; 0 where sky.

    The camera pose is the one the tables give that camera's sample_data (its own timestamp and ego pose). By
    default the image is the written one (its intrinsics and size); pass `intrinsics` (3, 3) and `image_size`
    (H, W) for another (e.g. after resize and crop). Pixel (i, j) is the ray through u = j + 0.5, v = i + 0.5.
    """
    scene, k = load_scene(root, sample)
    K, height, width = _camera(scene, channel, intrinsics, image_size)
    return scene.depth_image(k, scene.sensor2global(k, channel), K, height, width)


def raycast_depth_at(root: str | os.PathLike, sample: str, channel: str, uv, intrinsics=None) -> np.ndarray:
    """(N,) float64 exact camera-space depth (metres) along the rays through image points uv (N, 2); 0 = sky.

    For comparing projected LiDAR returns with the scene at their exact sub-pixel positions.
    """
    scene, k = load_scene(root, sample)
    K, _, _ = _camera(scene, channel, intrinsics, None)
    return scene.depth_at(k, scene.sensor2global(k, channel), K, uv)
