"""The overfit gate at a tiny size (sqs/train/overfit.py): the demo pre-training recipe on one camera of one
synthetic sample, 150 steps, a 300-Gaussian D = 32 network rendered at 32 x 88.

Measured on this code (seed 0, one thread): PSNR 21.71 dB, depth AbsRel 0.089, surface share 0.444. The recipe
before it (lr 1e-3, no opacity term) reached 20.35 dB, 0.129 and 0.307 at the same step, under every
threshold below; the opacity term alone gave 20.34 dB, 0.121 and 0.398. The demo-size gate (PSNR >= 24 dB,
AbsRel <= 0.15, share >= 0.5 on six cameras) is bench/overfit.py's.
"""

import torch

from sqs.config import from_table
from sqs.data.dataset import ShardDataset
from sqs.train.overfit import overfit
from sqs.train.pretrain_config import PretrainConfig

TINY = {"model": {"num_gaussians": 300, "embed_dims": 32, "ffn_dims": 64, "pc_range": [-25, -25, -3, 25, 25, 5]},
        "loss": {"render_size": [32, 88]}, "input_size": [64, 176], "warmup_steps": 10}  # fmt: skip


def fit(dataset, **recipe):
    cfg = from_table(PretrainConfig, {"preset": "demo", **TINY, **recipe}, "test")
    return overfit(cfg, ShardDataset(dataset)[0], steps=150, every=75, cameras=slice(0, 1))


def test_the_demo_recipe_fits_one_camera_and_its_gaussians_find_the_surfaces(one_keyframe_with_occupancy):
    curve = fit(one_keyframe_with_occupancy)
    assert [p.step for p in curve] == [0, 75, 150]
    first, last = curve[0], curve[-1]
    assert last.loss < 0.5 * first.loss
    assert last.psnr >= 21.0 and last.depth_abs_rel <= 0.11 and last.surface_share >= 0.42, last
    assert last.surface_share > first.surface_share + 0.1  # the untrained network's Gaussians: 0.26
