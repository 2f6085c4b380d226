"""The detector's configuration (DetectorConfig) and its named presets; no torch here. The detector is
sqs/model/detector.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from sqs.config import BOX, IMAGE_SIDE, NON_NEGATIVE, POSITIVE, PROBABILITY, OneOf, Range
from sqs.model.interaction_config import InteractionConfig
from sqs.model.pretrainer_config import DEPTHS


@dataclass(frozen=True)
class DetectorConfig:
    """Every knob of the detector; defaults are SparseBEV's R50 704 x 256 configuration
    (`configs/r50_nuimg_704x256.py`).

    Image encoder: depth, backbone_norm ("batch_eval": SparseBEV's BatchNorm, scale and shift trained with the
        statistics fixed (`norm_eval=True`); "frozen": nothing trained; "batch": all trained;
        sqs/model/backbone.py), frozen_stages (SparseBEV: 1, the stem and layer1), fpn_strides (4 levels, or 5 for
        R101) and fpn_extra, how levels past stride 32 are made ("conv", or SparseBEV R101's "pool":
        sqs/model/fpn.py);
        grad_checkpoint recomputes each residual block in backward (SparseBEV's `with_cp`: 8 frames x 6 cameras
        of backbone activations would not fit a GPU at batch 1 otherwise).
    GridMask on the normalised training images (sqs/model/grid_mask.py): grid_mask_prob (0.7; 0 = off) and
        grid_mask_ratio (0.5), SparseBEV's `GridMask(ratio=0.5, prob=0.7)`.
    Queries and decoder:
        embed_dims D (256); num_queries Q (900, a square: a 30 x 30 BEV grid); num_layers (6) and share_layers
        (one set of weights for every step); num_heads and attn_dropout of SASA (8, 0.1); num_groups G and
        num_points P of the adaptive sampling (4, 4); mixing_out_points (128); ffn_dims, ffn_dropout (512, 0.1).
    Boxes: num_classes (10, DETECTION_CLASSES); pc_range, metres, LiDAR frame (the centre range of the queries:
        ±51.2 m, z -5..3); post_center_range: detections outside it are dropped (±61.2 m, z -10..10);
        max_detections (300 highest (query, class) scores) and score_threshold (0.05) at inference.
    Denoising: denoising_groups (10; 0 turns it off), dn_box_noise (0.5), dn_label_noise (0.5).
    Query interaction (SQS): interaction, an InteractionConfig (sqs/model/interaction_config.py; off by default,
        one module shared by every decoder step, as the steps share their weights).
    Frames: num_frames T, the keyframe and T - 1 past camera sweeps (SparseBEV: 8); 1 is the single-frame model.
    Input: image_size (H, W), the ingest size the preset expects; any size works.
    """

    depth: Annotated[int, OneOf(DEPTHS)] = 50
    backbone_norm: Annotated[str, OneOf(("batch", "frozen", "batch_eval"))] = "batch_eval"  # backbone.NORMS
    frozen_stages: Annotated[int, Range(ge=0, le=4)] = 1
    fpn_strides: Annotated[tuple[int, ...], POSITIVE] = (4, 8, 16, 32)  # sqs.model.fpn.PAPER_STRIDES
    fpn_extra: Annotated[str, OneOf(("conv", "pool"))] = "conv"  # sqs.model.fpn.EXTRA_LEVELS
    grid_mask_prob: Annotated[float, PROBABILITY] = 0.7
    grid_mask_ratio: Annotated[float, PROBABILITY] = 0.5
    embed_dims: Annotated[int, POSITIVE] = 256
    num_queries: Annotated[int, POSITIVE] = 900
    num_layers: Annotated[int, POSITIVE] = 6
    share_layers: bool = True
    num_heads: Annotated[int, POSITIVE] = 8
    attn_dropout: Annotated[float, PROBABILITY] = 0.1
    num_groups: Annotated[int, POSITIVE] = 4
    num_points: Annotated[int, POSITIVE] = 4
    mixing_out_points: Annotated[int, POSITIVE] = 128
    ffn_dims: Annotated[int, POSITIVE] = 512
    ffn_dropout: Annotated[float, PROBABILITY] = 0.1
    num_classes: Annotated[int, POSITIVE] = 10
    pc_range: Annotated[tuple[float, ...], BOX] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    post_center_range: Annotated[tuple[float, ...], BOX] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
    max_detections: Annotated[int, POSITIVE] = 300
    score_threshold: Annotated[float, PROBABILITY] = 0.05
    denoising_groups: Annotated[int, NON_NEGATIVE] = 10
    dn_box_noise: Annotated[float, NON_NEGATIVE] = 0.5
    dn_label_noise: Annotated[float, PROBABILITY] = 0.5
    interaction: InteractionConfig = field(default_factory=lambda: InteractionConfig(shared=True, param_dims=14))
    image_size: Annotated[tuple[int, int], IMAGE_SIDE] = (256, 704)
    num_frames: Annotated[int, POSITIVE] = 1
    grad_checkpoint: bool = False

    def __post_init__(self):
        grid = round(self.num_queries**0.5)
        if self.num_queries < 1 or grid * grid != self.num_queries:
            raise ValueError(f"num_queries: the queries start on a square BEV grid, expected a square number "
                             f"(e.g. 900 = 30 x 30, 196, 225), got {self.num_queries}")  # fmt: skip
        for name, divisor in (("num_heads", self.num_heads), ("num_groups", self.num_groups)):
            if self.embed_dims % divisor:
                raise ValueError(f"embed_dims ({self.embed_dims}) must divide by {name} ({divisor})")


PRESETS: dict[str, DetectorConfig] = {
    "paper": DetectorConfig(),
    # SparseBEV R101 1408 x 512 (the paper's second row, configs/r101_nuimg_1408x512.py) with its 5 FPN levels:
    # mmdet's FPN with `num_outs=5` and no extra convs, so the fifth is max_pool2d(P5, 1, stride=2), no weights.
    "paper_r101": DetectorConfig(depth=101, fpn_strides=(4, 8, 16, 32, 64), fpn_extra="pool",
                                 image_size=(512, 1408)),
    # A laptop-sized detector for the demo pipeline: ResNet-18, D = 128, 400 queries, 3 shared steps. Its backbone
    # is the demo pre-training's (trained BatchNorm, nothing frozen), so the scratch branch trains every layer the
    # SQS branch loads, rather than keeping a random stem and layer1 frozen.
    "demo": DetectorConfig(depth=18, backbone_norm="batch", frozen_stages=0, grid_mask_prob=0.0, embed_dims=128,
                           num_queries=400, num_layers=3, mixing_out_points=32, ffn_dims=256,
                           pc_range=(-40.0, -40.0, -5.0, 40.0, 40.0, 3.0),
                           post_center_range=(-50.0, -50.0, -10.0, 50.0, 50.0, 10.0), max_detections=100),
    # Tests and the smoke pipeline: tiny everything, the demo's backbone options. Neither laptop preset masks its
    # images: GridMask is SparseBEV's regulariser for 24-36 epochs, the laptop runs are a few hundred steps.
    "tiny": DetectorConfig(depth=18, backbone_norm="batch", frozen_stages=0, grid_mask_prob=0.0, embed_dims=32,
                           num_queries=64, num_layers=2, num_heads=4, mixing_out_points=8, ffn_dims=64,
                           pc_range=(-40.0, -40.0, -5.0, 40.0, 40.0, 3.0),
                           post_center_range=(-50.0, -50.0, -10.0, 50.0, 50.0, 10.0), max_detections=100,
                           denoising_groups=2, image_size=(64, 176),
                           interaction=InteractionConfig(k=8, num_heads=4, shared=True, param_dims=14)),
}  # fmt: skip
