"""Procedural driving scenes, ray-cast exactly and written in the real nuScenes on-disk layout (`sqs synth`).

    write_dataset(out, scenes, samples_per_scene, seed, image_size, version) -> summary dict
    raycast_depth(root, sample_token, channel, intrinsics=None, image_size=None) -> (H, W) exact depth
    raycast_depth_at(root, sample_token, channel, uv, intrinsics=None) -> (N,) exact depth at sub-pixel points
    load_scene(root, sample_token) -> (SyntheticScene, keyframe index)
"""

from sqs.data.synthetic.dataset import write_dataset
from sqs.data.synthetic.scene import SyntheticScene
from sqs.data.synthetic.truth import load_scene, raycast_depth, raycast_depth_at

__all__ = ["write_dataset", "SyntheticScene", "load_scene", "raycast_depth", "raycast_depth_at"]
