"""The SQS pre-training network: images -> ResNet + FPN -> Gaussian anchors -> decoder layers -> Gaussians.

The paper's Sections 3.2-3.3 on top of GaussianFormer-25600's encoder (docs/reference-model.md §3.1): multi-camera
images go through the image encoder; K learnable anchors with zero query features are refined by L decoder
layers (sparse 3D self-encoding, deformable cross-attention, FFN, Gaussian head); the last layer's Gaussians are
rendered into the cameras for the reconstruction loss (sqs/train/reconstruction_loss.py). Everything 3D is in the
sample's LiDAR frame.

Configuration is plain data (`ModelConfig`, sqs/model/pretrainer_config.py, with `PRESETS`, the two named ones):
- "paper": ResNet-101, K = 25,600, D = 128, 2 layers, FPN strides 8/16/32/64 (GaussianFormer's), 864 x 1600 input;
- "demo": ResNet-18, K = 3,000, D = 64, 2 layers, 256 x 704 input, trainable BatchNorm (no pre-trained
  weights are assumed), larger Gaussians (0.1-2 m) so a few thousand of them cover the images.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqs.model.decoder import GaussianDecoder
from sqs.model.gaussians import GaussianAnchors, Gaussians
from sqs.model.image_encoder import ImageEncoder
from sqs.model.pretrainer_config import ModelConfig


@dataclass
class PretrainOutput:
    """What `SQSPretrainer.forward` returns.

    gaussians: the last layer's Gaussians (what is rendered); layers: each layer's Gaussians, first to last;
    anchor: (B, K, A) the last layer's raw anchors; queries: (B, K, D) the last layer's query features
    (anchor + queries are the "Gaussian queries" that fine-tuning reuses).
    """

    gaussians: Gaussians
    layers: list[Gaussians]
    anchor: Tensor
    queries: Tensor


class SQSPretrainer(ImageEncoder):
    """forward(images (B, N, H, W, 3) RGB, uint8 0..255 or float in [0, 1]; intrinsics (B, N, 3, 3) pixels of the
    H x W images; cam2lidar (B, N, 4, 4); interactions: None, or one callable or None per decoder layer, see
    decoder.DecoderLayer) -> PretrainOutput with Gaussians (B, K, ...) in the LiDAR frame.

    The image encoder (ImageNet normalisation, ResNet, FPN) is sqs/model/image_encoder.py's. The occupancy model
    reuses this network whole (images -> Gaussians) with semantic channels in its layout.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg.depth, cfg.embed_dims, cfg.fpn_strides, cfg.backbone_norm, cfg.frozen_stages,
                         cfg.backbone_style, cfg.grad_checkpoint, cfg.dcn_stages, cfg.deform_groups)  # fmt: skip
        self.cfg = cfg
        self.anchors = GaussianAnchors(cfg.num_gaussians, cfg.embed_dims, cfg.layout)
        self.decoder = GaussianDecoder(
            cfg.num_layers, cfg.embed_dims, cfg.layout, cfg.pc_range, cfg.scale_range, cfg.fpn_strides,
            cfg.self_encoding_first_layer, voxel_size=cfg.voxel_size, kernel_size=cfg.conv_kernel,
            sparse_pool=cfg.sparse_pool, num_groups=cfg.num_groups, fixed_points=cfg.fixed_points,
            num_learnable_points=cfg.num_learnable_points, attn_drop=cfg.attn_drop, ffn_dims=cfg.ffn_dims,
            ffn_drop=cfg.ffn_drop, unit_xyz=cfg.unit_xyz, sampling_chunk=cfg.sampling_chunk,
            self_encoding_proj=cfg.self_encoding_proj,
        )  # fmt: skip

    def forward(self, images: Tensor, intrinsics: Tensor, cam2lidar: Tensor, interactions=None) -> PretrainOutput:
        b, n, h, w = images.shape[:4]
        if intrinsics.shape != (b, n, 3, 3) or cam2lidar.shape != (b, n, 4, 4):
            raise ValueError(f"intrinsics {tuple(intrinsics.shape)} / cam2lidar {tuple(cam2lidar.shape)}: expected "
                             f"({b}, {n}, 3, 3) / ({b}, {n}, 4, 4) to match images {tuple(images.shape)}")  # fmt: skip
        feature_maps = self.encode_images(images)
        anchor, queries = self.anchors(b)
        # Camera geometry stays in full precision under autocast (sqs/model/precision.py).
        dtype = torch.promote_types(feature_maps[0].dtype, torch.float32)
        anchors, queries = self.decoder(anchor, queries, feature_maps, intrinsics.to(dtype), cam2lidar.to(dtype),
                                        (h, w), interactions)  # fmt: skip
        layers = [self.decoder.decode(a) for a in anchors]
        return PretrainOutput(gaussians=layers[-1], layers=layers, anchor=anchors[-1], queries=queries)
