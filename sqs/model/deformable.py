"""Deformable cross-attention from Gaussian queries to multi-camera, multi-level image features.

GaussianFormer's `DeformableFeatureAggregation` with its CUDA op re-stated in plain torch
(docs/reference-model.md §2.4), step by step:
1. key points: P = 7 fixed offsets ((0,0,0), ±0.45 along each axis) plus 2 learned ones
   (sigmoid(Linear(query)) - 0.5), in units of the Gaussian's scales, rotated by its rotation and added to its
   mean: p = μ + R (o ⊙ s), metres in the LiDAR frame;
2. projection into every camera with lidar2img = K @ inv(cam2lidar) (the shard's `intrinsics` and
   `cam2lidar`): (u, v) = (x, y) / z in pixels of the input image; a projection is valid iff z > eps and
   0 < u < W, 0 < v < H (behind or outside a camera is masked);
3. attention weights: Linear(query + anchor embedding + camera embedding) -> (levels, points, groups) logits per
   camera; the camera embedding is an MLP of the raw 12 numbers of the camera's 3x4 lidar2img; softmax jointly
   over points x cameras x levels per group, over the valid projections only (`Entries`; about one camera in
   five to six sees a key point of the demo's ring): the others are left out as the dense formulation's -inf would
   leave them, and (in training) dropped entries get -inf, drawn over the dense (B, K, N, L, P, G) shape so the
   draws do not depend on which entries are valid; a group with no entry left gets all-zero weights;
   `weights_fc` starts at zero (uniform attention);
4. bilinear sampling of every level at every valid projection (grid_sample's rule, align_corners=False,
   zeros outside: the CUDA kernel's exact rule, with pixel centres at +0.5 as in the renderer) by one
   `F.embedding_bag` over a channels-last table of all the levels, weighted and summed over points, cameras
   and levels, each group of C / G channels with its own weights. tests/test_deformable.py checks both
   against the dense grid_sample / softmax formulation, in values and gradients;
5. output = cat([Linear(aggregated), query]) (GaussianFormer's residual_mode="cat"), width 2D.

Departures, both deliberate:
- key points are rotated by R (Σ = R S Sᵀ Rᵀ, the renderer's and SQS's convention) where GaussianFormer uses Rᵀ
  (its Σ = Rᵀ S² R); one convention for the Gaussians that are both rendered and attended from;
- a level of stride s and size (H_l, W_l) is sampled at (u / s, v / s) of its own pixels, where GaussianFormer
  stretches (u / W, v / H) over the whole map; the two agree when the image size divides by s.

Memory: the valid entries' samples, (M, L, C) floats for M valid (Gaussian, point, camera) entries, are kept for
backward, 4 M L C bytes per layer (M is about K P N / 5.5 on a six-camera ring: about 0.5 GB for 6 cameras,
4 levels, C = 128, K = 25,600, P = 9), besides the table, a channels-last copy of the maps; a fused kernel
(GaussianFormer's DAF) keeps neither. `sampling_chunk` > 0 samples that many Gaussians at a time and, under
autograd, recomputes each chunk's samples in backward (torch.utils.checkpoint) instead of keeping them: the
step then holds one chunk's samples at a time, for one more sampling pass in backward.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from sqs.model.gaussians import Gaussians
from sqs.model.precision import full_precision, full_precision_dtype

FIXED_KEY_POINTS = ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0), (0.0, -0.45, 0.0),
                    (0.0, 0.0, 0.45), (0.0, 0.0, -0.45))  # fmt: skip
PROJECTION_EPS = 1e-5  # metres; GaussianFormer's depth threshold


def linear_relu_ln(embed_dims: int, in_loops: int, out_loops: int, input_dims: int | None = None) -> list[nn.Module]:
    """GaussianFormer's MLP block: out_loops x ([Linear, ReLU] x in_loops, LayerNorm); the first Linear reads
    input_dims (default embed_dims) features."""
    layers: list[nn.Module] = []
    dims = embed_dims if input_dims is None else input_dims
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(dims, embed_dims), nn.ReLU(inplace=True)]
            dims = embed_dims
        layers.append(nn.LayerNorm(embed_dims))
    return layers


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Unit quaternions (..., 4) w, x, y, z -> rotation matrices (..., 3, 3)."""
    w, x, y, z = quats.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))


@full_precision
def key_points(means: Tensor, quats: Tensor, scales: Tensor, offsets: Tensor) -> Tensor:
    """μ + R (o ⊙ s). means, scales (B, K, 3) metres; quats (B, K, 4); offsets (B, K, P, 3) in scale units.

    Returns (B, K, P, 3) metres, LiDAR frame, float32 (or float64) under autocast too (sqs/model/precision.py).
    """
    local = offsets * scales[:, :, None]
    return means[:, :, None] + torch.einsum("bkij,bkpj->bkpi", quat_to_rotmat(quats), local)


@full_precision
def lidar_to_image(intrinsics: Tensor, cam2lidar: Tensor) -> Tensor:
    """intrinsics (B, N, 3, 3) pixels, cam2lidar (B, N, 4, 4) -> lidar2img (B, N, 3, 4) = K @ inv(cam2lidar)[:3],
    float32 (or float64) under autocast too: CUDA has no half-precision inverse (sqs/model/precision.py)."""
    dtype = full_precision_dtype(intrinsics, cam2lidar)
    return intrinsics.to(dtype) @ torch.linalg.inv(cam2lidar.to(dtype))[..., :3, :]


@full_precision
def project(points: Tensor, lidar2img: Tensor, image_hw: Sequence[int], eps: float = PROJECTION_EPS):
    """Project points into every camera.

    points (B, K, P, 3) metres; lidar2img (B, N, 3, 4); image_hw (H, W) pixels.
    Returns uv (B, N, K, P, 2) pixel coordinates (pixel (i, j) covers [j, j+1) x [i, i+1)) and valid
    (B, N, K, P): in front of the camera (z > eps) and strictly inside the image. uv is float32 (or float64)
    under autocast too: in half precision 1 / z near eps overflows, and uv loses pixels.
    """
    height, width = image_hw
    dtype = full_precision_dtype(points, lidar2img)
    points, lidar2img = points.to(dtype), lidar2img.to(dtype)
    cam = torch.einsum("bnij,bkpj->bnkpi", lidar2img[..., :3], points) + lidar2img[:, :, None, None, :, 3]
    z = cam[..., 2]
    uv = cam[..., :2] / z.clamp_min(eps)[..., None]
    u, v = uv.unbind(-1)
    valid = (z > eps) & (u > 0) & (u < width) & (v > 0) & (v < height)
    return uv, valid


class Entries(NamedTuple):
    """The valid (b, k, p, n) projections, each (M,) int64, in (b, k) order: what is sampled and weighed."""

    b: Tensor
    k: Tensor
    p: Tensor
    n: Tensor

    @classmethod
    def of(cls, valid: Tensor) -> "Entries":
        """valid (B, N, K, P) -> its True entries."""
        return cls(*valid.permute(0, 2, 3, 1).nonzero(as_tuple=True))

    def select(self, rows: Tensor) -> "Entries":
        return Entries(*(t[rows] for t in self))


def aggregate(feature_maps: Sequence[Tensor], strides: Sequence[int], uv: Tensor, weights: Tensor,
              chunk: int = 0, valid: Tensor | None = None) -> Tensor:  # fmt: skip
    """Weighted sum of bilinear samples over points, cameras and levels, from dense weights.

    feature_maps: L tensors (B, N, C, H_l, W_l); strides: L pixel strides; uv (B, N, K, P, 2) pixels;
    weights (B, K, P, N, L, G); valid (B, N, K, P) or None (every entry). Returns (B, K, C); channel c uses group
    c // (C / G)'s weights. Only valid entries are sampled: the caller's weights must be zero elsewhere, and
    they get no gradient there (the masked softmax gives them none). chunk: see `aggregate_entries`.
    """
    b, n, k, p = uv.shape[:4]
    if valid is None:
        valid = torch.ones(b, n, k, p, dtype=torch.bool, device=uv.device)
    e = Entries.of(valid)
    return aggregate_entries(feature_maps, strides, uv[e.b, e.n, e.k, e.p], weights[e.b, e.k, e.p, e.n], e, k, chunk)


def aggregate_entries(feature_maps: Sequence[Tensor], strides: Sequence[int], uv: Tensor, weights: Tensor,
                      entries: Entries, num_gaussians: int, chunk: int = 0) -> Tensor:  # fmt: skip
    """The weighted sum over the entries: uv (M, 2) pixels and weights (M, L, G) of each entry.

    feature_maps: L tensors (B, N, C, H_l, W_l); strides: L pixel strides. Returns (B, K, C), K = num_gaussians.
    chunk > 0: `chunk` Gaussians at a time, each chunk recomputed in backward when autograd records (the same
    values and gradients, up to summation order; see the module docstring).
    """
    b, n = feature_maps[0].shape[:2]
    dtype = torch.promote_types(feature_maps[0].dtype, uv.dtype)
    tables = [fmap.to(dtype).permute(0, 1, 3, 4, 2).flatten(0, 3) for fmap in feature_maps]
    table = torch.cat(tables) if len(tables) > 1 else tables[0]  # (sum_l B N H_l W_l, C), channels last
    sizes = [tuple(fmap.shape[3:]) for fmap in feature_maps]
    if chunk <= 0 or chunk >= num_gaussians:
        return _aggregate(strides, sizes, (b, n, num_gaussians), uv, weights, entries.b, entries.k, entries.n, table)
    recompute = torch.is_grad_enabled() and any(t.requires_grad for t in (uv, weights, table))
    parts = []
    for start in range(0, num_gaussians, chunk):
        size = min(chunk, num_gaussians - start)
        rows = ((entries.k >= start) & (entries.k < start + size)).nonzero().squeeze(1)
        e = entries.select(rows)
        args = (strides, sizes, (b, n, size), uv[rows], weights[rows], e.b, e.k - start, e.n, table)
        parts.append(checkpoint(_aggregate, *args, use_reentrant=False, preserve_rng_state=False) if recompute
                     else _aggregate(*args))  # fmt: skip
    return torch.cat(parts, 1)


def _aggregate(strides: Sequence[int], sizes: Sequence[tuple[int, int]], shape: tuple[int, int, int], uv: Tensor,
               weights: Tensor, bi: Tensor, ki: Tensor, ni: Tensor, table: Tensor) -> Tensor:  # fmt: skip
    """`aggregate_entries` of one set of entries at once, from the levels' stacked channels-last table.

    shape (B, N, K); uv (M, 2); weights (M, L, G); bi, ki, ni (M,) each entry's sample, Gaussian and camera.
    Each entry reads its 4 bilinear neighbours in each level: one `embedding_bag` over the table gives the
    (M, L, C) samples without a dense (B, N, C, K, P) tensor, and the entries' weighted samples are summed into
    their Gaussian's row. grid_sample's rule (align_corners=False, zeros outside): level pixel (i, j) has its
    centre at image pixel ((j + 0.5) s, (i + 0.5) s).
    """
    b, n, k = shape
    num_levels, g = weights.shape[1:]
    uv = uv.to(table.dtype)
    taps, tap_weights, first_row = [], [], 0
    for stride, (h, w) in zip(strides, sizes):
        index, weight = bilinear_taps(uv[:, 0] / stride - 0.5, uv[:, 1] / stride - 0.5, h, w)
        taps.append(index + (first_row + (bi * n + ni) * (h * w))[:, None])
        tap_weights.append(weight)
        first_row += b * n * h * w
    samples = F.embedding_bag(torch.stack(taps, 1).flatten(0, 1), table, mode="sum",
                              per_sample_weights=torch.stack(tap_weights, 1).flatten(0, 1))  # fmt: skip
    c = table.shape[1]
    samples = samples.view(-1, num_levels, g, c // g) * weights[..., None].to(table.dtype)
    out = samples.new_zeros(b * k, g, c // g).index_add_(0, bi * k + ki, samples.sum(1))
    return out.view(b, k, c)


def bilinear_taps(x: Tensor, y: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """The 4 bilinear neighbours of points in a map's own pixel coordinates (pixel centres at integers).

    x, y (M,) -> row-major flat indices (M, 4) into the (height, width) map and their weights (M, 4); a neighbour
    outside the map weighs 0 (index 0), grid_sample's zeros padding.
    """
    x0, y0 = x.detach().floor(), y.detach().floor()
    fx, fy = x - x0, y - y0
    cols = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)
    rows = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    index = torch.where(inside, rows * width + cols, 0).long()
    return index, weight * inside.to(weight.dtype)


class DeformableAggregation(nn.Module):
    """Gaussian queries attend to image features around their projected key points.

    Args:
        embed_dims: D (divisible by num_groups).
        strides: pixel stride of each feature level (the FPN's strides).
        num_groups: G weight groups over the channels (GaussianFormer: 4).
        fixed_points: fixed key-point offsets in units of the Gaussian's scales.
        num_learnable_points: learned offsets per Gaussian, each in [-0.5, 0.5] scale units (GaussianFormer: 2).
        attn_drop: training-time probability of dropping an attention entry (GaussianFormer: 0.15).
        sampling_chunk: Gaussians sampled at a time, recomputed in backward (0 = all at once; see `aggregate`).

    forward(queries (B, K, D), anchor_embed (B, K, D), gaussians (means, quats, scales used),
            feature_maps [L x (B, N, D, H_l, W_l)], intrinsics (B, N, 3, 3), cam2lidar (B, N, 4, 4),
            image_hw (H, W)) -> (B, K, 2D) = cat([aggregated, queries]).
    """

    def __init__(self, embed_dims: int, strides: Sequence[int], num_groups: int = 4,
                 fixed_points: Sequence[Sequence[float]] = FIXED_KEY_POINTS, num_learnable_points: int = 2,
                 attn_drop: float = 0.15, sampling_chunk: int = 0):  # fmt: skip
        super().__init__()
        if embed_dims % num_groups:
            raise ValueError(f"embed_dims ({embed_dims}) must divide by num_groups ({num_groups})")
        self.strides, self.num_groups, self.attn_drop = tuple(strides), num_groups, attn_drop
        self.sampling_chunk = sampling_chunk
        self.register_buffer("fixed_points", torch.tensor(fixed_points, dtype=torch.float32), persistent=False)
        self.num_learnable_points = num_learnable_points
        self.num_points = len(fixed_points) + num_learnable_points
        self.learnable_fc = nn.Linear(embed_dims, 3 * num_learnable_points) if num_learnable_points else None
        self.camera_encoder = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2, input_dims=12))
        self.weights_fc = nn.Linear(embed_dims, len(self.strides) * self.num_points * num_groups)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.camera_encoder:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
        if self.learnable_fc is not None:
            nn.init.xavier_uniform_(self.learnable_fc.weight)
            nn.init.zeros_(self.learnable_fc.bias)
        nn.init.zeros_(self.weights_fc.weight)  # uniform attention at the start
        nn.init.zeros_(self.weights_fc.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def offsets(self, queries: Tensor) -> Tensor:
        """(B, K, D) -> (B, K, P, 3) key-point offsets in scale units: the fixed ones, then the learned ones."""
        b, k = queries.shape[:2]
        fixed = self.fixed_points.to(queries.dtype).expand(b, k, -1, -1)
        if self.learnable_fc is None:
            return fixed
        learned = torch.sigmoid(self.learnable_fc(queries)).unflatten(-1, (self.num_learnable_points, 3)) - 0.5
        return torch.cat([fixed, learned], dim=2)

    def attention_weights(self, queries: Tensor, anchor_embed: Tensor, lidar2img: Tensor, valid: Tensor,
                          entries: Entries | None = None) -> Tensor:  # fmt: skip
        """Softmax weights (M, L, G) of the valid entries, jointly over each group's P x N x L entries; zero
        where dropped, and in a group with no entry left.

        queries, anchor_embed (B, K, D); lidar2img (B, N, 3, 4); valid (B, N, K, P); entries: Entries.of(valid)
        (given when the caller has it). The dropout draws one number per (b, k, p, n, l, g), valid or not, in
        the order of the (B, K, N, L, P, G) logits, so that the draws do not depend on which entries are valid.
        """
        e = Entries.of(valid) if entries is None else entries
        b, k = queries.shape[:2]
        n, num_levels = lidar2img.shape[1], len(self.strides)
        cam_embed = self.camera_encoder(lidar2img.flatten(-2))  # (B, N, D)
        logits = self.weights_fc((queries + anchor_embed)[:, :, None] + cam_embed[:, None])  # (B, K, N, L*P*G)
        logits = logits.view(b, k, n, num_levels, self.num_points, self.num_groups)
        draws = torch.rand_like(logits) if self.training and self.attn_drop > 0 else None
        logits = logits[e.b, e.k, e.n, :, e.p].to(torch.promote_types(logits.dtype, torch.float32))  # (M, L, G)
        if draws is not None:
            logits = logits.masked_fill(draws[e.b, e.k, e.n, :, e.p] <= self.attn_drop, float("-inf"))
        group = e.b * k + e.k  # (M,) the entry's Gaussian
        top = logits.new_full((b * k, self.num_groups), float("-inf"))
        top = top.scatter_reduce(0, group[:, None].expand(-1, self.num_groups), logits.detach().amax(1), "amax")
        missing = torch.isneginf(top)  # (B K, G): no entry left in the group
        exp = torch.exp(logits - top.masked_fill(missing, 0.0)[group][:, None])
        total = exp.new_zeros(b * k, self.num_groups).index_add_(0, group, exp.sum(1))
        return exp / total.masked_fill(missing, 1.0)[group][:, None]

    def forward(self, queries: Tensor, anchor_embed: Tensor, gaussians: Gaussians, feature_maps: Sequence[Tensor],
                intrinsics: Tensor, cam2lidar: Tensor, image_hw: Sequence[int]) -> Tensor:  # fmt: skip
        if len(feature_maps) != len(self.strides):
            raise ValueError(f"feature_maps: expected {len(self.strides)} levels (strides {self.strides}), "
                             f"got {len(feature_maps)}")  # fmt: skip
        points = key_points(gaussians.means, gaussians.quats, gaussians.scales, self.offsets(queries))
        lidar2img = lidar_to_image(intrinsics, cam2lidar)
        uv, valid = project(points, lidar2img, image_hw)
        e = Entries.of(valid)
        weights = self.attention_weights(queries, anchor_embed, lidar2img, valid, e)
        sampled = aggregate_entries(feature_maps, self.strides, uv[e.b, e.n, e.k, e.p], weights, e, queries.shape[1],
                                    self.sampling_chunk)  # fmt: skip
        return torch.cat([self.output_proj(sampled), queries], dim=-1)
