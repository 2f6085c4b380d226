"""The pre-training network's configuration (ModelConfig) and its named presets; no torch here (a stage's
parameters are read whenever a pipeline is loaded). The network is sqs/model/pretrainer.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import BOX, IMAGE_SIDE, INCREASING, NON_NEGATIVE, POSITIVE, PROBABILITY, OneOf, Range

DEPTHS = (18, 34, 50, 101)  # sqs.model.backbone.ARCHITECTURES
BOTTLENECK_DEPTHS = (50, 101)  # the ResNets whose 3x3 convs can be DCNs
BACKBONE_STRIDES = (4, 8, 16, 32)  # sqs.model.fpn.BACKBONE_STRIDES: C2..C5
# 7 x GaussianFormer-144000, the largest in either paper; a count past it is a typo, and its step would not fit a
# GPU (sqs/train/memory_floor.py)
MAX_GAUSSIANS = 1_000_000
MAX_LAYERS = 64  # decoder layers (the papers use 2 to 6)
SEMANTICS_ACTIVATIONS = ("softplus", "identity")  # GaussianFormer-25600's and -144000's (sqs/model/gaussians.py)


@dataclass(frozen=True)
class ModelConfig:
    """Every knob of the pre-training network. Defaults follow GaussianFormer-25600 + SQS where the paper is
    silent; the paper fixes the backbone family, the FPN strides, K = 25,600 and 2 layers.

    Image encoder:
        depth: ResNet depth, 18 / 34 / 50 / 101.
        backbone_norm: "frozen" (FrozenBatchNorm2d, GaussianFormer's fixed BN) or "batch".
        frozen_stages: 0 = none; k = stem + layer1..k get no gradients (GaussianFormer: 1).
        backbone_style: "pytorch" (torchvision checkpoints) or "caffe" (FCOS3D's R101 checkpoint).
        dcn_stages: per ResNet stage (layer1..4), DCNv2 in its bottlenecks' 3x3 convs (the paper's R101-DCN:
            (false, false, true, true)); deform_groups: the DCNs' offset groups (1).
        grad_checkpoint: recompute backbone blocks in backward (GaussianFormer's with_cp), saves memory.
        fpn_strides: the FPN's output strides: (4, 8, 16, 32) (paper) or (8, 16, 32, 64) (GaussianFormer).
    Gaussians:
        embed_dims: D, the query width, also the FPN width (GaussianFormer: 128).
        num_gaussians: K.
        sh_degree: None for RGB colours, else 0..3 SH (the SQS fork configures 4; its rasteriser uses <= 3).
        has_color, num_semantics: colour channels on or off, and class scores per Gaussian; pre-training uses
            colour and no semantics, the occupancy model (sqs/model/occupancy_model.py) the reverse.
        has_opacity: an opacity per Gaussian (GaussianFormer's `include_opa`: True in gs25600, False in
            gs144000, whose Gaussians all have opacity 1).
        semantics_activation: "softplus" (gs25600) or "identity" (gs144000) on the class scores.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, LiDAR frame: where the means live.
        scale_range: (s_min, s_max) metres for the Gaussians' scales (GaussianFormer: 0.08-0.64).
    Decoder:
        num_layers: L (paper: 2; GaussianFormer: 4).
        self_encoding_first_layer: GaussianFormer skips the sparse conv in the first layer (queries are zero).
        self_encoding_proj: a Linear after the sparse conv (GaussianFormer's `use_out_proj`: gs25600 True,
            gs144000 False).
        voxel_size, conv_kernel: the self-encoding's voxels (0.5 m) and kernel (5).
        sparse_pool: how Gaussians sharing a voxel feed the sparse conv: "first" (GaussianFormer-like) or "mean".
        num_groups, fixed_points, num_learnable_points, attn_drop: the deformable attention (4, 7, 2, 0.15).
        sampling_chunk: Gaussians the deformable attention samples at a time, recomputed in backward (0 = all at
            once); bounds its kept samples to one chunk's (sqs/model/deformable.py; bench/memory.py measures it).
        ffn_dims, ffn_drop: FFN hidden width (512) and dropout (0.1).
        unit_xyz: the largest position step per layer, metres per axis ((4, 4, 1) in gs25600).
    Input:
        image_size: (H, W) the preset expects, i.e. the ingest size; the network accepts any size.
    """

    depth: Annotated[int, OneOf(DEPTHS)] = 101
    backbone_norm: Annotated[str, OneOf(("batch", "frozen"))] = "frozen"
    frozen_stages: Annotated[int, Range(ge=0, le=4)] = 1
    backbone_style: Annotated[str, OneOf(("pytorch", "caffe"))] = "pytorch"
    dcn_stages: tuple[bool, bool, bool, bool] = (False, False, False, False)
    deform_groups: Annotated[int, POSITIVE] = 1
    grad_checkpoint: bool = False
    fpn_strides: Annotated[tuple[int, ...], POSITIVE] = (4, 8, 16, 32)  # sqs.model.fpn.PAPER_STRIDES
    embed_dims: Annotated[int, POSITIVE] = 128
    num_gaussians: Annotated[int, Range(gt=0, le=MAX_GAUSSIANS)] = 25_600
    sh_degree: Annotated[int, Range(ge=0, le=3)] | None = 3
    has_color: bool = True
    num_semantics: Annotated[int, NON_NEGATIVE] = 0
    has_opacity: bool = True
    semantics_activation: Annotated[str, OneOf(SEMANTICS_ACTIVATIONS)] = "softplus"
    pc_range: Annotated[tuple[float, ...], BOX] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    scale_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (0.08, 0.64)
    num_layers: Annotated[int, Range(gt=0, le=MAX_LAYERS)] = 2
    self_encoding_first_layer: bool = False
    self_encoding_proj: bool = True
    voxel_size: Annotated[float, POSITIVE] = 0.5
    conv_kernel: Annotated[int, POSITIVE] = 5
    sparse_pool: Annotated[str, OneOf(("first", "mean"))] = "first"
    num_groups: Annotated[int, POSITIVE] = 4
    fixed_points: tuple[tuple[float, float, float], ...] = (  # sqs.model.deformable.FIXED_KEY_POINTS
        (0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, -0.45, 0.0), (0.0, 0.0, 0.45),
        (0.0, 0.0, -0.45))  # fmt: skip
    num_learnable_points: Annotated[int, NON_NEGATIVE] = 2
    attn_drop: Annotated[float, PROBABILITY] = 0.15
    sampling_chunk: Annotated[int, NON_NEGATIVE] = 0
    ffn_dims: Annotated[int, POSITIVE] = 512
    ffn_drop: Annotated[float, PROBABILITY] = 0.1
    unit_xyz: Annotated[tuple[float, float, float], POSITIVE] = (4.0, 4.0, 1.0)
    image_size: Annotated[tuple[int, int], IMAGE_SIDE] = (864, 1600)

    def __post_init__(self):
        if any(self.dcn_stages) and self.depth not in BOTTLENECK_DEPTHS:
            raise ValueError(f"dcn_stages: deformable convolutions need a bottleneck ResNet (depth "
                             f"{' or '.join(map(str, BOTTLENECK_DEPTHS))}), not depth {self.depth}")
        strides = tuple(self.fpn_strides)
        if not strides or strides[0] not in BACKBONE_STRIDES or any(b != 2 * a for a, b in zip(strides, strides[1:])):
            raise ValueError(f"fpn_strides: expected doubling strides starting at one of {BACKBONE_STRIDES}, e.g. "
                             f"(4, 8, 16, 32) or (8, 16, 32, 64); got {strides}")

    @property
    def layout(self):
        """The anchors' AnchorLayout (sqs/model/gaussians.py)."""
        from sqs.model.gaussians import AnchorLayout

        return AnchorLayout(self.sh_degree, self.num_semantics, self.has_color, self.has_opacity,
                            self.semantics_activation)  # fmt: skip


# The paper's image encoder: FCOS3D's ResNet-101-DCN (caffe style, DCNv2 in stages 3 and 4), its BatchNorm and
# stem + stage 1 frozen, and GaussianFormer's FPN (start_level=1, one on_output extra conv: strides 8-64)
# (GaussianFormer's config/_base_/model.py, docs/reference-model.md §2.1; sqs.model.fpn.GAUSSIANFORMER_STRIDES).
PAPER_BACKBONE = {"depth": 101, "backbone_norm": "frozen", "frozen_stages": 1, "backbone_style": "caffe",
                  "dcn_stages": (False, False, True, True), "fpn_strides": (8, 16, 32, 64)}

PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(**PAPER_BACKBONE),
    "demo": ModelConfig(
        depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=64, num_gaussians=3_000, sh_degree=None,
        scale_range=(0.1, 2.0), ffn_dims=256, image_size=(256, 704),
    ),  # fmt: skip
}
