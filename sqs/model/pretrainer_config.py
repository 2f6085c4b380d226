"""The pre-training network's configuration (ModelConfig) and its named presets; no torch here (a stage's
parameters are read whenever a pipeline is loaded). The network is sqs/model/pretrainer.py.
"""

from __future__ import annotations

from dataclasses import dataclass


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
    fpn_strides: tuple[int, ...] = (4, 8, 16, 32)  # sqs.model.fpn.PAPER_STRIDES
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
    fixed_points: tuple[tuple[float, float, float], ...] = (  # sqs.model.deformable.FIXED_KEY_POINTS
        (0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, -0.45, 0.0), (0.0, 0.0, 0.45),
        (0.0, 0.0, -0.45))  # fmt: skip
    num_learnable_points: int = 2
    attn_drop: float = 0.15
    ffn_dims: int = 512
    ffn_drop: float = 0.1
    unit_xyz: tuple[float, float, float] = (4.0, 4.0, 1.0)
    image_size: tuple[int, int] = (864, 1600)

    @property
    def layout(self):
        """The anchors' AnchorLayout (sqs/model/gaussians.py)."""
        from sqs.model.gaussians import AnchorLayout

        return AnchorLayout(self.sh_degree, self.num_semantics, self.has_color)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "demo": ModelConfig(
        depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64, num_gaussians=3_000, sh_degree=None,
        scale_range=(0.1, 2.0), ffn_dims=256, image_size=(256, 704),
    ),  # fmt: skip
}
