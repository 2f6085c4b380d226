"""Query interaction: task queries attend to their k nearest pre-trained Gaussian queries (paper §3.5).

SQS fine-tunes a downstream sparse model beside the frozen pre-trained one. For every sample the frozen model
gives K Gaussians (anchor g_k: mean, scale, rotation, opacity, colour) with their query features q_k; those with
opacity < α_thresh are dropped (sqs/infer/export.py does that once, offline). Then, for a task query q_t at
position μ_t:

    q_t <- LocalAttn(q_t + MLP(μ_t), q_k + MLP(g_k)),   k ranging over the k Gaussians nearest to μ_t (3D, metres)

LocalAttn here is multi-head attention with one query token (q_t + MLP(μ_t)) over its k neighbour tokens
(q_k + MLP(g_k), used as keys and values), an output projection, dropout, a residual onto the task query's
content q_t (the position embedding steers the attention, it is not added to the content, as in DETR) and a
LayerNorm: q_t <- LN(q_t + Dropout(Attn(...))).

The paper leaves open, and this module makes explicit (defaults and why):
    k = 16           the cited "spatial-aware local attention" (MTR, Shi et al. 2022) attends to 16 neighbours;
                     at GaussianFormer's density (25,600 Gaussians in 100 x 100 x 8 m, before the opacity filter)
                     16 neighbours lie within about 2.3 m, a few voxels of context per query.
    num_heads = 8    MTR's and SparseBEV's head count; the width per head stays 16 at D = 128.
    dropout = 0.0    the decoder's dropouts (FFN, deformable attention entries) stay where GaussianFormer has
                     them; the new block adds none by default.
    residual + LN    a post-norm residual, like every other block of the Gaussian decoder.
α_thresh and where the module sits in a decoder belong to the export and to the host model
(sqs/infer/export.py, sqs/model/occupancy_model.py).

MLP(μ_t) and MLP(g_k) are GaussianFormer's embedding block ([Linear, ReLU, LN] x 2, deformable.linear_relu_ln).
μ_t is normalised to [0, 1] over `pc_range` first; g_k is the row built by `gaussian_params` (mean normalised
the same way, then scale, quaternion, opacity, colour). q_k keeps the pre-trained width D_g: MLP(g_k) maps into
D_g, and the attention's key/value projections map D_g to the task width D, so any pre-trained model plugs into
any host.

Neighbour search (`knn`): exact k nearest by Euclidean distance, masked Gaussians excluded, never as a dense
Q x G distance matrix (25,600 x 25,600 in float32 would be 2.6 GB): queries are grouped into spatial blocks
along a Z-order curve and each block searches only the Gaussians near it, with an exactness test and a brute
force fallback for the queries that fail it (see `knn`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sqs.model.deformable import linear_relu_ln
from sqs.model.interaction_config import DEFAULT_PC_RANGE, InteractionConfig
from sqs.model.precision import full_precision


def gaussian_params(means: Tensor, scales: Tensor, quats: Tensor, opacities: Tensor, colors: Tensor,
                    pc_range: Sequence[float] = DEFAULT_PC_RANGE) -> Tensor:  # fmt: skip
    """The g_k row the interaction embeds: (..., 11 + 3 S) = [mean in [0, 1] over pc_range | scale (metres) |
    quat (w, x, y, z) | opacity | colour], from means (..., 3) metres, scales (..., 3) metres, quats (..., 4),
    opacities (...), colors (..., 3) RGB or (..., S, 3) SH coefficients (flattened coefficient-major)."""
    lo, hi = means.new_tensor(pc_range[:3]), means.new_tensor(pc_range[3:])
    colors = colors.flatten(-2) if colors.dim() == means.dim() + 1 else colors
    return torch.cat([(means - lo) / (hi - lo), scales, quats, opacities[..., None], colors], dim=-1)


def param_dims(num_sh: int = 1) -> int:
    """Width of a `gaussian_params` row for colours of `num_sh` coefficients per channel (1 = RGB)."""
    return 11 + 3 * num_sh


@dataclass
class PretrainedQueries:
    """One batch of exported Gaussian queries, padded to G per sample.

    feats (B, G, D_g) the frozen model's query features; params (B, G, P) `gaussian_params` rows;
    means (B, G, 3) metres, LiDAR frame; mask (B, G) bool, True for real (kept) Gaussians, False for padding.
    """

    feats: Tensor
    params: Tensor
    means: Tensor
    mask: Tensor

    def to(self, device=None, dtype=None, non_blocking: bool = False) -> PretrainedQueries:
        return PretrainedQueries(self.feats.to(device, dtype, non_blocking=non_blocking),
                                 self.params.to(device, dtype, non_blocking=non_blocking),
                                 self.means.to(device, dtype, non_blocking=non_blocking),
                                 self.mask.to(device, non_blocking=non_blocking))  # fmt: skip

    def pin_memory(self) -> PretrainedQueries:
        """In page-locked memory (a DataLoader with pin_memory=True calls it), for asynchronous copies to CUDA."""
        return PretrainedQueries(self.feats.pin_memory(), self.params.pin_memory(), self.means.pin_memory(),
                                 self.mask.pin_memory())  # fmt: skip


CANDIDATE_MASK_ELEMENTS = 1 << 22  # (blocks x points) booleans per candidate search of `knn`


def _morton(cells: Tensor) -> Tensor:
    """(N, 3) non-negative int64 cell coordinates below 1024 -> (N,) Z-order codes (3 x 10 interleaved bits)."""

    def spread(v: Tensor) -> Tensor:  # 10 bits -> every third bit
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        return (v | (v << 2)) & 0x09249249

    return spread(cells[:, 0]) | (spread(cells[:, 1]) << 1) | (spread(cells[:, 2]) << 2)


def _knn_dense(qp: Tensor, pts: Tensor, k: int, chunk: int) -> tuple[Tensor, Tensor]:
    """Exact k nearest of every row of qp (M, 3) among pts (G, 3), G >= k, chunk rows at a time.
    Returns idx (M, k), squared distances (M, k), ascending."""
    idx, d2 = [], []
    for start in range(0, qp.shape[0], chunk):
        a = qp[start:start + chunk]
        # Squared differences summed per axis, not |a|² - 2 a·b + |b|²: no cancellation, and no matrix product
        # that TF32 or autocast would round (they cost exact neighbours, sqs/model/precision.py).
        exact = (a[:, None, 0] - pts[None, :, 0]).square()
        for axis in (1, 2):
            exact += (a[:, None, axis] - pts[None, :, axis]).square()
        near_d2, nearest = exact.topk(k, dim=1, largest=False, sorted=True)
        idx.append(nearest)
        d2.append(near_d2)
    return torch.cat(idx), torch.cat(d2)


@torch.no_grad()
@full_precision
def knn(query_pos: Tensor, points: Tensor, k: int, mask: Tensor | None = None,
        chunk: int = 256) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The k nearest points of every query by Euclidean distance, exact, without a Q x G distance matrix.

    query_pos (B, Q, 3), points (B, G, 3), mask (B, G) bool (True = searchable; None = all).
    Returns idx (B, Q, k') int64 into G, dist (B, Q, k') (ascending, the inputs' units), valid (B, Q, k') bool,
    with k' = min(k, G); an entry is invalid where fewer than k' points are searchable (its idx is then 0).
    Distances are ranked in float32 (float64 inputs: float64) whatever the autocast state: in half precision
    the |b|² - 2 a·b ranking loses the exact neighbours (sqs/model/precision.py).

    How: queries are sorted along a Z-order curve and cut into blocks of `chunk` neighbouring queries. A block
    searches only the points inside its bounding box grown by a radius R (R: the 90th percentile of the k-th
    neighbour distance of 64 evenly picked queries, found by brute force). A query's answer is provably exact when
    its k-th distance is at most its distance to the grown box's faces (every point outside is farther); the
    few queries that fail this test are searched again against all points. Memory: chunk x (candidates)
    distances at a time; time about Q x (candidates per block) instead of Q x G. Host syncs: a few per sample
    (the mask's nonzero, the candidate counts of all blocks, the list to search again), none per block.
    """
    b, q = query_pos.shape[:2]
    g = points.shape[1]
    kk = min(k, g)
    device = query_pos.device
    idx = torch.zeros(b, q, kk, dtype=torch.long, device=device)
    dist = torch.full((b, q, kk), float("inf"), dtype=query_pos.dtype, device=device)
    for bi in range(b):
        keep = torch.arange(g, device=device) if mask is None else mask[bi].nonzero().squeeze(1)
        pts, qs = points[bi, keep], query_pos[bi]
        kv = min(kk, pts.shape[0])  # searchable points may be fewer than k'
        if kv == 0 or q == 0:
            continue
        d2 = torch.empty(q, kv, dtype=qs.dtype, device=device)
        found = torch.empty(q, kv, dtype=torch.long, device=device)
        # Radius from a sample of queries, so that most blocks find their answers inside the grown box.
        sample = qs[torch.linspace(0, q - 1, min(q, 64), device=device).long()]  # no RNG draw
        _, sample_d2 = _knn_dense(sample, pts, kv, 64)
        radius = sample_d2[:, -1].sqrt().quantile(0.9) if sample.shape[0] > 1 else sample_d2[:, -1].sqrt().max()
        lo_all = qs.min(0).values
        cell = (qs.max(0).values - lo_all).max().clamp_min(1e-6) / 1023
        order = _morton(((qs - lo_all) / cell).long().clamp(0, 1023)).argsort()
        # Every block's grown box at once (the last block padded with its own last query: same box), and each
        # block's candidates from one nonzero over (blocks, points): a few host syncs per sample, not three per
        # block (a CUDA stream would wait on each).
        blocks = -(-q // chunk)
        padded = torch.cat([order, order[-1:].expand(blocks * chunk - q)]).view(blocks, chunk)
        members = qs[padded]  # (blocks, chunk, 3)
        block_lo, block_hi = members.min(1).values - radius, members.max(1).values + radius  # (blocks, 3)
        ok = torch.zeros(q, dtype=torch.bool, device=device)  # per position in `order`: answered exactly
        per = max(1, CANDIDATE_MASK_ELEMENTS // pts.shape[0])  # blocks per candidate mask
        for first in range(0, blocks, per):
            lo, hi = block_lo[first:first + per, None], block_hi[first:first + per, None]  # (n, 1, 3)
            within = ((pts >= lo) & (pts <= hi)).all(-1)  # (n, G')
            counts = within.sum(1).tolist()
            candidates = within.nonzero()[:, 1].split(counts)  # per block, ascending point indices
            for block, (count, inside) in enumerate(zip(counts, candidates), start=first):
                if count < kv:
                    continue  # searched again against all points below
                start = block * chunk
                rows = order[start:start + chunk]
                a = qs[rows]
                lo, hi = block_lo[block], block_hi[block]
                near, near_d2 = _knn_dense(a, pts[inside], kv, chunk)
                margin = torch.minimum(a - lo, hi - a).min(-1).values
                ok[start:start + chunk] = near_d2[:, -1] <= margin.square()
                found[rows], d2[rows] = inside[near], near_d2
        redo = order[(~ok).nonzero().squeeze(1)]  # block by block, in block order, as they were found
        if redo.numel():
            found[redo], d2[redo] = _knn_dense(qs[redo], pts, kv, chunk)
        idx[bi, :, :kv] = keep[found]
        dist[bi, :, :kv] = d2.sqrt()
    return idx, dist, torch.isfinite(dist)


class QueryInteraction(nn.Module):
    """q_t <- LN(q_t + LocalAttn(q_t + MLP(μ_t), q_k + MLP(g_k))) over each task query's k nearest Gaussians.

    Args:
        embed_dims: D, the task queries' width (divisible by num_heads).
        gaussian_dims: D_g, the pre-trained query features' width.
        param_dims: P, the width of the g_k rows (`gaussian_params`: 11 + 3 x SH coefficients; 14 for RGB).
        k: neighbours per task query (default 16, see the module docstring).
        num_heads: attention heads (default 8).
        dropout: on the attention output before the residual (default 0).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres, to normalise μ_t; use the same range as
            `gaussian_params` did for the means in g_k.
        knn_chunk: task queries per spatial block of the neighbour search (`knn`).

    forward(queries (B, Q, D), query_pos (B, Q, 3) metres, gauss_feats (B, G, D_g), gauss_params (B, G, P),
            gauss_pos (B, G, 3) metres, gauss_mask (B, G) bool or None) -> (B, Q, D).
    A query with no searchable Gaussian (all masked) gets a zero attention output, i.e. q_t <- LN(q_t).
    Gradients reach the queries, query_pos (through MLP(μ_t)) and the module's weights; the neighbour choice
    itself is not differentiable.
    """

    def __init__(self, embed_dims: int, gaussian_dims: int, param_dims: int = param_dims(1), k: int = 16,
                 num_heads: int = 8, dropout: float = 0.0, pc_range: Sequence[float] = DEFAULT_PC_RANGE,
                 knn_chunk: int = 256):  # fmt: skip
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims ({embed_dims}) must divide by num_heads ({num_heads})")
        if k < 1:
            raise ValueError(f"k: expected >= 1 neighbours, got {k}")
        self.embed_dims, self.gaussian_dims, self.k, self.num_heads = embed_dims, gaussian_dims, k, num_heads
        self.knn_chunk = knn_chunk
        self.register_buffer("pc_min", torch.tensor(pc_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("pc_extent", torch.tensor([hi - lo for lo, hi in zip(pc_range[:3], pc_range[3:])],
                                                       dtype=torch.float32), persistent=False)  # fmt: skip
        self.pos_mlp = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2, input_dims=3))
        self.gauss_mlp = nn.Sequential(*linear_relu_ln(gaussian_dims, 1, 2, input_dims=param_dims))
        self.q_proj = nn.Linear(embed_dims, embed_dims)
        self.k_proj = nn.Linear(gaussian_dims, embed_dims)
        self.v_proj = nn.Linear(gaussian_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, queries: Tensor, query_pos: Tensor, gauss_feats: Tensor, gauss_params: Tensor,
                gauss_pos: Tensor, gauss_mask: Tensor | None = None) -> Tensor:  # fmt: skip
        b, q, d = queries.shape
        g = gauss_feats.shape[1]
        if query_pos.shape != (b, q, 3) or gauss_pos.shape != (b, g, 3) or gauss_params.shape[:2] != (b, g):
            raise ValueError(f"query_pos {tuple(query_pos.shape)}, gauss_pos {tuple(gauss_pos.shape)}, gauss_params "
                             f"{tuple(gauss_params.shape)}: expected ({b}, {q}, 3), ({b}, {g}, 3), ({b}, {g}, P) "
                             f"for queries {tuple(queries.shape)}, gauss_feats {tuple(gauss_feats.shape)}")
        if g == 0:
            return self.norm(queries)
        idx, _, valid = knn(query_pos.detach(), gauss_pos.detach(), self.k, gauss_mask, self.knn_chunk)
        kk, h = idx.shape[-1], self.num_heads

        pos = (query_pos - self.pc_min.to(query_pos.dtype)) / self.pc_extent.to(query_pos.dtype)
        query = self.q_proj(queries + self.pos_mlp(pos)).view(b, q, h, d // h)
        memory = gauss_feats.to(queries.dtype) + self.gauss_mlp(gauss_params.to(queries.dtype))  # (B, G, D_g)
        # Project every Gaussian once, then gather its neighbours' keys and values: G projections, not Q x k.
        keys, values = self.k_proj(memory), self.v_proj(memory)
        flat = (idx + torch.arange(b, device=idx.device)[:, None, None] * g).flatten()
        keys = keys.flatten(0, 1)[flat].view(b, q, kk, h, d // h)
        values = values.flatten(0, 1)[flat].view(b, q, kk, h, d // h)

        # Broadcast products summed over one axis, not einsum: einsum lowers these to B x Q x H matrix products of
        # 1 x (D / H) by (D / H) x k, far slower on CPU than one elementwise pass. Layout (B, Q, k, H) throughout.
        logits = (query[:, :, None] * keys).sum(-1) / (d // h) ** 0.5
        logits = logits.masked_fill(~valid[..., None], float("-inf"))
        none = ~valid.any(-1)  # (B, Q): nothing to attend to
        weights = logits.masked_fill(none[:, :, None, None], 0.0).softmax(2)
        weights = weights * (~none)[:, :, None, None].to(weights.dtype)
        attended = (weights[..., None] * values).sum(2).reshape(b, q, d)
        return self.norm(queries + self.dropout(self.out_proj(attended)))

    def forward_pretrained(self, queries: Tensor, query_pos: Tensor, pretrained: PretrainedQueries) -> Tensor:
        """`forward` with the exported queries packed in a `PretrainedQueries`."""
        return self(queries, query_pos, pretrained.feats, pretrained.params, pretrained.means, pretrained.mask)


def check_placement(layers: Sequence[int], num_layers: int) -> tuple[int, ...]:
    """Validated, sorted, de-duplicated decoder-layer indices for interaction placement."""
    out = tuple(sorted(set(int(i) for i in layers)))
    if any(not 0 <= i < num_layers for i in out):
        raise ValueError(f"interaction layers {tuple(layers)}: expected indices in 0..{num_layers - 1}")
    return out



class QueryInteractions(nn.ModuleDict):
    """The interaction modules of one host model, built from its InteractionConfig: keyed by decoder layer
    ("0", "1", ...), or one module under "shared" when `cfg.shared`; empty when `cfg.enabled` is False.

    `at(layer, pretrained)` is the contract every host uses: the callable (queries (B, Q, D), positions (B, Q, 3)
    metres) -> queries that layer runs, or None where it runs none.
    """

    def __init__(self, cfg: InteractionConfig, embed_dims: int, num_layers: int):
        super().__init__()
        self.placement: tuple[int, ...] = ()
        if not cfg.enabled:
            return
        self.placement = check_placement(cfg.layers or range(num_layers), num_layers)
        for key in ("shared",) if cfg.shared else [str(i) for i in self.placement]:
            self[key] = QueryInteraction(embed_dims, cfg.gaussian_dims, cfg.param_dims, k=cfg.k,
                                         num_heads=cfg.num_heads, dropout=cfg.dropout, pc_range=cfg.pc_range,
                                         knn_chunk=cfg.knn_chunk)  # fmt: skip

    def at(self, layer: int, pretrained: PretrainedQueries):
        if layer not in self.placement:
            return None
        module = self["shared"] if "shared" in self else self[str(layer)]
        return lambda queries, positions: module.forward_pretrained(queries, positions, pretrained)
