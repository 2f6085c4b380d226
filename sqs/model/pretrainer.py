"""The SQS pre-training network: images -> ResNet + FPN -> Gaussian anchors -> decoder layers -> Gaussians.

The paper's Sections 3.2-3.3 on top of GaussianFormer-25600's encoder (docs/reference-model.md §3.1): multi-camera
images go through the image encoder; K learnable anchors with zero query features are refined by L decoder
layers (sparse 3D self-encoding, deformable cross-attention, FFN, Gaussian head); the last layer's Gaussians are
rendered into the cameras for the reconstruction loss (sqs/train/reconstruction_loss.py). Everything 3D is in the
sample's LiDAR frame.

Configuration is plain data (`ModelConfig`); `PRESETS` holds the two named ones:
- "paper": ResNet-101, K = 25,600, D = 128, 2 layers, FPN strides 4/8/16/32, 864 x 1600 input;
- "demo": ResNet-18, K = 3,000, D = 64, 2 layers, 256 x 704 input, trainable BatchNorm (no pre-trained
  weights are assumed), larger Gaussians (0.1-2 m) so a few thousand of them cover the images.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from sqs.model.decoder import GaussianDecoder
from sqs.model.deformable import FIXED_KEY_POINTS
from sqs.model.fpn import PAPER_STRIDES
from sqs.model.gaussians import AnchorLayout, GaussianAnchors, Gaussians
from sqs.model.image_encoder import ImageEncoder


@dataclass(frozen=True)
class ModelConfig:
    """Every knob of the pre-training network. Defaults follow GaussianFormer-25600 + SQS where the paper is
    silent; the paper fixes the backbone family, the FPN strides, K = 25,600 and 2 layers.

    Image encoder:
        depth: ResNet depth, 18 / 34 / 50 / 101.
        backbone_norm: "frozen" (FrozenBatchNorm2d, GaussianFormer's fixed BN) or "batch".
        frozen_stages: 0 = none; k = stem + layer1..k get no gradients (GaussianFormer: 1).
        backbone_style: "pytorch" (torchvision checkpoints) or "caffe" (FCOS3D's R101 checkpoint).
        grad_checkpoint: recompute backbone blocks in backward (GaussianFormer's with_cp), saves memory.
        fpn_strides: the FPN's output strides: (4, 8, 16, 32) (paper) or (8, 16, 32, 64) (GaussianFormer).
    Gaussians:
        embed_dims: D, the query width, also the FPN width (GaussianFormer: 128).
        num_gaussians: K.
        sh_degree: None for RGB colours, else 0..3 SH (the SQS fork configures 4; its rasteriser uses <= 3).
        has_color, num_semantics: colour channels on or off, and class scores per Gaussian; pre-training uses
            colour and no semantics, the occupancy model (sqs/model/occupancy_model.py) the reverse.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, LiDAR frame: where the means live.
        scale_range: (s_min, s_max) metres for the Gaussians' scales (GaussianFormer: 0.08-0.64).
    Decoder:
        num_layers: L (paper: 2; GaussianFormer: 4).
        self_encoding_first_layer: GaussianFormer skips the sparse conv in the first layer (queries are zero).
        voxel_size, conv_kernel: the self-encoding's voxels (0.5 m) and kernel (5).
        sparse_pool: how Gaussians sharing a voxel feed the sparse conv: "first" (GaussianFormer-like) or "mean".
        num_groups, fixed_points, num_learnable_points, attn_drop: the deformable attention (4, 7, 2, 0.15).
        ffn_dims, ffn_drop: FFN hidden width (512) and dropout (0.1).
        unit_xyz: the largest position step per layer, metres per axis ((4, 4, 1) in gs25600).
    Input:
        image_size: (H, W) the preset expects, i.e. the ingest size; the network accepts any size.
    """

    depth: int = 101
    backbone_norm: str = "frozen"
    frozen_stages: int = 1
    backbone_style: str = "pytorch"
    grad_checkpoint: bool = False
    fpn_strides: tuple[int, ...] = PAPER_STRIDES
    embed_dims: int = 128
    num_gaussians: int = 25_600
    sh_degree: int | None = 3
    has_color: bool = True
    num_semantics: int = 0
    pc_range: tuple[float, ...] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    scale_range: tuple[float, float] = (0.08, 0.64)
    num_layers: int = 2
    self_encoding_first_layer: bool = False
    voxel_size: float = 0.5
    conv_kernel: int = 5
    sparse_pool: str = "first"
    num_groups: int = 4
    fixed_points: tuple[tuple[float, float, float], ...] = FIXED_KEY_POINTS
    num_learnable_points: int = 2
    attn_drop: float = 0.15
    ffn_dims: int = 512
    ffn_drop: float = 0.1
    unit_xyz: tuple[float, float, float] = (4.0, 4.0, 1.0)
    image_size: tuple[int, int] = (864, 1600)

    @property
    def layout(self) -> AnchorLayout:
        return AnchorLayout(self.sh_degree, self.num_semantics, self.has_color)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "demo": ModelConfig(
        depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64, num_gaussians=3_000, sh_degree=None,
        scale_range=(0.1, 2.0), ffn_dims=256, image_size=(256, 704),
    ),  # fmt: skip
}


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
                         cfg.backbone_style, cfg.grad_checkpoint)  # fmt: skip
        self.cfg = cfg
        self.anchors = GaussianAnchors(cfg.num_gaussians, cfg.embed_dims, cfg.layout)
        self.decoder = GaussianDecoder(
            cfg.num_layers, cfg.embed_dims, cfg.layout, cfg.pc_range, cfg.scale_range, cfg.fpn_strides,
            cfg.self_encoding_first_layer, voxel_size=cfg.voxel_size, kernel_size=cfg.conv_kernel,
            sparse_pool=cfg.sparse_pool, num_groups=cfg.num_groups, fixed_points=cfg.fixed_points,
            num_learnable_points=cfg.num_learnable_points, attn_drop=cfg.attn_drop, ffn_dims=cfg.ffn_dims,
            ffn_drop=cfg.ffn_drop, unit_xyz=cfg.unit_xyz,
        )  # fmt: skip

    def forward(self, images: Tensor, intrinsics: Tensor, cam2lidar: Tensor, interactions=None) -> PretrainOutput:
        b, n, h, w = images.shape[:4]
        if intrinsics.shape != (b, n, 3, 3) or cam2lidar.shape != (b, n, 4, 4):
            raise ValueError(f"intrinsics {tuple(intrinsics.shape)} / cam2lidar {tuple(cam2lidar.shape)}: expected "
                             f"({b}, {n}, 3, 3) / ({b}, {n}, 4, 4) to match images {tuple(images.shape)}")  # fmt: skip
        feature_maps = self.encode_images(images)
        anchor, queries = self.anchors(b)
        dtype = feature_maps[0].dtype
        anchors, queries = self.decoder(anchor, queries, feature_maps, intrinsics.to(dtype), cam2lidar.to(dtype),
                                        (h, w), interactions)  # fmt: skip
        layers = [self.decoder.decode(a) for a in anchors]
        return PretrainOutput(gaussians=layers[-1], layers=layers, anchor=anchors[-1], queries=queries)
