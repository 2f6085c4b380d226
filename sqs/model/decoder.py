"""The Gaussian transformer decoder: L layers that refine the Gaussian anchors from image features.

GaussianFormer's encoder (`gaussian_encoder.py`, docs/reference-model.md §2.3), which the SQS authors' pre-training
uses unchanged, has this layer order:

    first layer:   deformable -> FFN -> norm -> head
    other layers:  self-encoding -> norm -> deformable -> FFN -> norm -> head

- self-encoding: the Gaussians' means are voxelised (0.5 m) and a kernel-5 submanifold sparse conv (no bias)
  then a Linear mixes neighbouring queries (gs25600's `use_out_proj=True`; gs144000 has no Linear:
  `self_encoding_proj=False`); its output *replaces* the queries (no residual). The first layer
  skips it because the queries are still all zero there (`self_encoding_first_layer` turns it on).
- deformable: cross-attention to the image features (deformable.py), output cat([attended, queries]) of width 2D.
- FFN (`AsymmetricFFN`): x = LN(x_2D); Linear(2D->F), ReLU, Dropout, Linear(F->D), Dropout, plus Linear(2D->D)(x).
- head (GaussianFormer's refinement module): an MLP of (queries + anchor embedding) predicts a new anchor row.
  Only the position is a delta: xyz_logit += (2 sigmoid(out) - 1) * 4 unit_xyz / range, so a step moves at most
  about unit_xyz metres (GaussianFormer's restrict_xyz, unit_xyz = (4, 4, 1) m in gs25600). Scale, rotation,
  opacity, colour and semantics (whichever the layout has) are re-predicted each layer; the rotation is
  L2-normalised. Activations (sigmoid on position, scale, opacity, softplus or identity on semantics) are applied
  when the anchor is decoded (gaussians.decode_anchor).
- anchor embedding: one encoder shared by all layers embeds each part of the raw anchor (xyz, scale, quat, opacity,
  colour) with its own MLP, sums them and applies an output MLP; it is recomputed after every head but the last.

Nothing is detached between layers (as in GaussianFormer). The paper uses 2 layers, GaussianFormer 4.

A host model may hand each layer an `interaction(queries, gaussians) -> queries` callable (the fine-tuning query
interaction, sqs/model/interaction.py); it runs after the self-encoding and its norm, before the deformable
attention, where the SQS fork's op order puts its "interact" op.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sqs.model.deformable import DeformableAggregation, linear_relu_ln
from sqs.model.gaussians import AnchorLayout, Gaussians, decode_anchor, safe_sigmoid
from sqs.model.sparse_conv import SubMConv3d, voxelize


class AnchorEncoder(nn.Module):
    """Raw anchors (B, K, A) -> embeddings (B, K, D): per-part MLPs of the raw numbers, summed, then an MLP."""

    def __init__(self, embed_dims: int, layout: AnchorLayout):
        super().__init__()
        self.parts = layout.parts()
        self.part_fcs = nn.ModuleDict({
            name: nn.Sequential(*linear_relu_ln(embed_dims, 1, 2, input_dims=s.stop - s.start))
            for name, s in self.parts.items()
        })  # fmt: skip
        self.output_fc = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2))

    def forward(self, anchor: Tensor) -> Tensor:
        summed = sum(self.part_fcs[name](anchor[..., s]) for name, s in self.parts.items())
        return self.output_fc(summed)


class SelfEncoding(nn.Module):
    """Sparse 3D self-encoding: queries (B, K, D) at Gaussian means (B, K, 3) -> new queries (B, K, D).

    Submanifold conv over the voxelised means (see sparse_conv.py for duplicates), then a Linear when
    `output_proj` (GaussianFormer's `use_out_proj`: True in gs25600; gs144000 leaves it out and has no such
    parameters). No residual: the output replaces the queries.
    """

    def __init__(self, embed_dims: int, pc_range: Sequence[float], voxel_size: float = 0.5, kernel_size: int = 5,
                 pool: str = "first", output_proj: bool = True):  # fmt: skip
        super().__init__()
        self.pc_range, self.voxel_size = tuple(pc_range), voxel_size
        self.conv = SubMConv3d(embed_dims, embed_dims, kernel_size, bias=False, pool=pool)
        self.output_proj = nn.Linear(embed_dims, embed_dims) if output_proj else None

    def forward(self, queries: Tensor, means: Tensor) -> Tensor:
        coords, shape = voxelize(means, self.pc_range, self.voxel_size)
        out = self.conv(queries.flatten(0, 1), coords, shape).unflatten(0, queries.shape[:2])
        return out if self.output_proj is None else self.output_proj(out)


class AsymmetricFFN(nn.Module):
    """(B, K, 2D) -> (B, K, D): pre-LayerNorm, a 2-layer MLP, and a Linear projection of the input as identity."""

    def __init__(self, in_dims: int, embed_dims: int, hidden_dims: int, dropout: float = 0.1):
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_dims)
        self.layers = nn.Sequential(nn.Linear(in_dims, hidden_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                    nn.Linear(hidden_dims, embed_dims), nn.Dropout(dropout))  # fmt: skip
        self.identity_fc = nn.Linear(in_dims, embed_dims)

    def forward(self, x: Tensor) -> Tensor:
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)


class GaussianHead(nn.Module):
    """Refinement: (queries, anchor, anchor_embed) -> the next anchor (B, K, A), raw space.

    out = Scale ∘ Linear(D -> A) ∘ ([Linear, ReLU] x 2, LN) x 2 (queries + anchor_embed); the xyz logits move by a
    bounded delta, the rest of the row is replaced (quat normalised).

    Args:
        unit_xyz: the largest step per layer in metres, per axis (about; exact at the middle of the range).
    """

    def __init__(self, embed_dims: int, layout: AnchorLayout, pc_range: Sequence[float],
                 unit_xyz: Sequence[float] = (4.0, 4.0, 1.0)):  # fmt: skip
        super().__init__()
        self.layout = layout
        self.layers = nn.Sequential(*linear_relu_ln(embed_dims, 2, 2), nn.Linear(embed_dims, layout.dims))
        self.out_scale = nn.Parameter(torch.ones(layout.dims))  # mmcv Scale: one learnable factor per output
        extent = [hi - lo for lo, hi in zip(pc_range[:3], pc_range[3:])]
        # d sigmoid / dx = 1/4 at 0: a logit step of 4 unit / extent moves the mean by about `unit` metres.
        self.register_buffer("max_logit_step", torch.tensor([4 * u / e for u, e in zip(unit_xyz, extent)]),
                             persistent=False)  # fmt: skip

    def forward(self, queries: Tensor, anchor: Tensor, anchor_embed: Tensor) -> Tensor:
        out = self.layers(queries + anchor_embed) * self.out_scale
        lay = self.layout
        step = (2 * safe_sigmoid(out[..., lay.xyz]) - 1) * self.max_logit_step.to(out.dtype)
        xyz = anchor[..., lay.xyz] + step
        quat = F.normalize(out[..., lay.quat], dim=-1)
        return torch.cat([xyz, out[..., lay.scale], quat, out[..., lay.quat.stop:]], dim=-1)  # the rest: replaced


class DecoderLayer(nn.Module):
    """One refinement step; see the module docstring for the order of its operations.

    forward(queries (B, K, D), anchor (B, K, A), anchor_embed (B, K, D), feature_maps [L x (B, N, D, H_l, W_l)],
            intrinsics (B, N, 3, 3), cam2lidar (B, N, 4, 4), image_hw, interaction=None)
        -> (queries (B, K, D), anchor (B, K, A)); `interaction(queries, gaussians) -> queries`, when given, runs
        before the deformable attention.
    """

    def __init__(self, embed_dims: int, layout: AnchorLayout, pc_range: Sequence[float],
                 scale_range: Sequence[float], strides: Sequence[int], self_encoding: bool, *, voxel_size: float,
                 kernel_size: int, sparse_pool: str, num_groups: int, fixed_points: Sequence[Sequence[float]],
                 num_learnable_points: int, attn_drop: float, ffn_dims: int, ffn_drop: float,
                 unit_xyz: Sequence[float], sampling_chunk: int = 0, self_encoding_proj: bool = True):  # fmt: skip
        super().__init__()
        self.layout, self.pc_range, self.scale_range = layout, tuple(pc_range), tuple(scale_range)
        self.self_encoding = (
            SelfEncoding(embed_dims, pc_range, voxel_size, kernel_size, sparse_pool, self_encoding_proj)
            if self_encoding else None
        )  # fmt: skip
        self.self_encoding_norm = nn.LayerNorm(embed_dims) if self_encoding else None
        self.deformable = DeformableAggregation(embed_dims, strides, num_groups, fixed_points, num_learnable_points,
                                                attn_drop, sampling_chunk)  # fmt: skip
        self.ffn = AsymmetricFFN(2 * embed_dims, embed_dims, ffn_dims, ffn_drop)
        self.ffn_norm = nn.LayerNorm(embed_dims)
        self.head = GaussianHead(embed_dims, layout, pc_range, unit_xyz)

    def forward(self, queries: Tensor, anchor: Tensor, anchor_embed: Tensor, feature_maps: Sequence[Tensor],
                intrinsics: Tensor, cam2lidar: Tensor, image_hw: Sequence[int],
                interaction: Callable[[Tensor, Gaussians], Tensor] | None = None) -> tuple[Tensor, Tensor]:  # fmt: skip
        gaussians = decode_anchor(anchor, self.layout, self.pc_range, self.scale_range)
        if self.self_encoding is not None:
            queries = self.self_encoding_norm(self.self_encoding(queries, gaussians.means))
        if interaction is not None:
            queries = interaction(queries, gaussians)
        queries = self.deformable(queries, anchor_embed, gaussians, feature_maps, intrinsics, cam2lidar, image_hw)
        queries = self.ffn_norm(self.ffn(queries))
        return queries, self.head(queries, anchor, anchor_embed)


class GaussianDecoder(nn.Module):
    """A stack of L decoder layers with one shared anchor encoder.

    forward(anchor (B, K, A), queries (B, K, D), feature_maps, intrinsics, cam2lidar, image_hw, interactions=None)
    -> (anchors: L tensors (B, K, A), one per layer; queries (B, K, D) after the last layer); `interactions`, when
    given, holds one `interaction` callable or None per layer (see DecoderLayer).
    """

    def __init__(self, num_layers: int, embed_dims: int, layout: AnchorLayout, pc_range: Sequence[float],
                 scale_range: Sequence[float], strides: Sequence[int], self_encoding_first_layer: bool = False,
                 **layer_options):  # fmt: skip
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers: expected >= 1, got {num_layers}")
        self.anchor_encoder = AnchorEncoder(embed_dims, layout)
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dims, layout, pc_range, scale_range, strides, i > 0 or self_encoding_first_layer,
                         **layer_options)  # fmt: skip
            for i in range(num_layers)
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # GaussianFormer's init_weights: Xavier-uniform for every matrix outside the heads (the heads keep
        # PyTorch's default init), then the modules' own inits (the deformable weights start at zero).
        for name, p in self.named_parameters():
            if p.dim() == 2 and ".head." not in name:
                nn.init.xavier_uniform_(p)
        for layer in self.layers:
            layer.deformable.reset_parameters()

    def forward(self, anchor: Tensor, queries: Tensor, feature_maps: Sequence[Tensor], intrinsics: Tensor,
                cam2lidar: Tensor, image_hw: Sequence[int],
                interactions: Sequence[Callable[[Tensor, Gaussians], Tensor] | None] | None = None,
                ) -> tuple[list[Tensor], Tensor]:  # fmt: skip
        if interactions is not None and len(interactions) != len(self.layers):
            raise ValueError(f"interactions: expected one entry (or None) per layer, {len(self.layers)}, "
                             f"got {len(interactions)}")  # fmt: skip
        anchor_embed = self.anchor_encoder(anchor)
        anchors = []
        for i, layer in enumerate(self.layers):
            interaction = None if interactions is None else interactions[i]
            queries, anchor = layer(queries, anchor, anchor_embed, feature_maps, intrinsics, cam2lidar, image_hw,
                                    interaction)  # fmt: skip
            anchors.append(anchor)
            if i < len(self.layers) - 1:
                anchor_embed = self.anchor_encoder(anchor)
        return anchors, queries

    def decode(self, anchor: Tensor) -> Gaussians:
        first = self.layers[0]
        return decode_anchor(anchor, first.layout, first.pc_range, first.scale_range)
