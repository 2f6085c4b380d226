"""Procedural driving scenes, ray-cast exactly and written in the real nuScenes on-disk layout (`sqs synth`).

    write_dataset(out, scenes=2, samples_per_scene=4, seed=0, image_size=(900, 1600), version="v1.0-mini",
                  world="classic") -> dict
    raycast_depth(root, sample_token, channel, intrinsics=None, image_size=None) -> (H, W) float32 exact depth
    raycast_depth_at(root, sample_token, channel, uv, intrinsics=None) -> (N,) float64 exact depth at image points
    load_scene(root, sample_token) -> (SyntheticScene, keyframe index)

Depth is camera-space z in metres, 0 where a ray meets only sky; pixel (i, j) is the ray through u = j + 0.5,
v = i + 0.5 (pixel (i, j) covers [j, j+1) x [i, i+1)). The files follow nuScenes exactly; see `dataset.py` for the
layout, `scene.py` for the timing of the sensors and `worlds.py` (docs/synthetic.md) for the world presets.
"""

from sqs.data.synthetic.dataset import write_dataset
from sqs.data.synthetic.scene import SyntheticScene
from sqs.data.synthetic.truth import load_scene, raycast_depth, raycast_depth_at

__all__ = ["write_dataset", "SyntheticScene", "load_scene", "raycast_depth", "raycast_depth_at"]
