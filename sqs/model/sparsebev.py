"""SparseBEV's decoder layer and its parts (MCG-NJU/SparseBEV `models/sparsebev_transformer.py`,
`models/sparsebev_sampling.py`; docs/reference-model.md §4), in plain torch.

One layer refines B x Q box queries, each a feature (D) and a box in the query code (sqs/model/box_coder.py:
centre normalised to [0, 1] over pc_range, log w/l/h, sin/cos yaw, velocity):

    q = q + MLP_pos(centre)                                   [Linear, LN, ReLU] x 2 of the normalised centre
    q = LN(q + SASA(q))                                       scale-adaptive self-attention
    q = QueryInteraction(q, centre)      (optional, SQS)      the k nearest pre-trained Gaussian queries
    s = AdaptiveSampling(q, box, image features)              G groups x T·P points per query, (B, Q, G, TP, D/G)
    q = LN(AdaptiveMixing(s, q))                              channel then point mixing, + q
    q = LN(q + FFN(q))
    logits = cls_branch(q) (C classes); box = refine(box, reg_branch(q))

- SASA: multi-head attention whose logits get an additive -τ_h · d_ij, d_ij the BEV distance (metres) between
  query boxes i and j and τ = Linear(D -> heads)(q_i), weight 0 and bias U(0, 2) at the start: each head has its
  own receptive field, a query's own feature decides how local it looks. Dropout 0.1 on the attention weights.
  Blocked pairs (query denoising groups) get -inf.
- AdaptiveSampling: offsets = Linear(D -> G·P·3)(q) (weight 0, bias U(-0.5, 0.5): points start spread through
  the box) in units of the box's size, in the box frame (x along its length, y its width, z up), rotated by its
  yaw, added to its centre; every point is projected into the cameras and sampled in the first camera that sees
  it (SparseBEV keeps one view per point), bilinearly on every FPN level, the levels weighted by
  softmax_L(Linear(D -> G·P·L)(q)); group g samples channels g·D/G .. (g+1)·D/G - 1 of the features.
- Frames (SparseBEV's temporal sampling): with T frames (the keyframe and T - 1 past camera sweeps) every point
  is sampled in each frame, moved back by the box's velocity times the frame's age (xy - v·Δt) and projected with
  that frame's lidar2img, so each group has T·P points, frame-major. Time enters only there and through the
  mixing, whose point-mixing matrix gives each frame's points their own columns: SparseBEV has no learnt time
  embedding. The velocity is regressed as a displacement over the gap to the previous frame and divided by it.
  With T = 1 there is no warp and the velocity is regressed in m/s.
- AdaptiveMixing (AdaMixer's): per group, M = (D/G x D/G) and S = (P_out x P) generated from q by one Linear
  (weight 0 at the start); x <- ReLU(LN(x M)), x <- ReLU(LN(S x)), flattened, Linear(G·P_out·D/G -> D), + q.
- FFN: Linear(D -> F), ReLU, Dropout, Linear(F -> D), Dropout, + identity.
- Heads: cls = [Linear, LN, ReLU] x 2 -> Linear(C), last bias -log(99) (prior 0.01); reg = [Linear, ReLU] x 2
  -> Linear(10). Refinement: centre = sigmoid(Δ + logit(centre)), every other number replaced by the prediction.

Departures, all deliberate:
- a point no camera sees contributes zeros (SparseBEV samples it in view 0, where it falls outside the image and
  bilinear padding gives nearly zeros);
- feature maps are sampled as this project's deformable aggregation does (align_corners=False, level of stride s
  sampled at (u / s, v / s)), where SparseBEV stretches normalised image coordinates over each level with
  align_corners=True; the bilinear taps of every level and frame are read by one embedding bag
  (`sample_one_view`) from one channels-last table the detector builds once per forward (`feature_table`), and
  the attention is written out over nn.MultiheadAttention's parameters (`ScaleAdaptiveSelfAttention`), both
  equal to the grid_sample / nn.MultiheadAttention formulation (tests/test_detector_equivalence.py);
- no gradient checkpointing and no CUDA sampling kernel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sqs.model.box_coder import decode_boxes, to_metric_code
from sqs.model.deformable import bilinear_taps, project

PRIOR_PROB = 0.01  # initial foreground probability of the classification branch (mmcv bias_init_with_prob)


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class ScaleAdaptiveSelfAttention(nn.Module):
    """forward(queries (B, Q, D), centers_xy (B, Q, 2) metres, blocked (Q, Q) bool or None) -> (B, Q, D) = q + attn.

    `attention` holds nn.MultiheadAttention's parameters (in_proj, out_proj); the attention itself is written
    out (`biased_attention`) because nn.MultiheadAttention's path costs more: its float mask goes through a
    masked_fill and a "safe" softmax that scans every row for all -inf (no row here is: each query sees itself).
    """

    def __init__(self, embed_dims: int, num_heads: int = 8, dropout: float = 0.1):
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.attention = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.gen_tau = nn.Linear(embed_dims, num_heads)
        nn.init.zeros_(self.gen_tau.weight)
        nn.init.uniform_(self.gen_tau.bias, 0.0, 2.0)

    def forward(self, queries: Tensor, centers_xy: Tensor, blocked: Tensor | None = None) -> Tensor:
        with torch.no_grad():
            dist = torch.cdist(centers_xy.float(), centers_xy.float()).to(queries.dtype)  # (B, Q, Q)
        tau = self.gen_tau(queries).transpose(1, 2)  # (B, heads, Q): one scale per head and query
        # bias (B, heads, Q, Q) = -τ_i d_ij, row i uses query i's τ; blocked pairs -inf (added: exp gives them 0,
        # and the softmax's backward then gives them no gradient, as masked_fill would)
        if blocked is None:
            bias = -dist[:, None] * tau[..., None]
        else:
            blocked_bias = torch.zeros(blocked.shape, dtype=queries.dtype, device=queries.device)
            bias = torch.addcmul(blocked_bias.masked_fill_(blocked, float("-inf")), tau[..., None], -dist[:, None])
        return queries + self.biased_attention(queries, bias)

    def biased_attention(self, x: Tensor, bias: Tensor) -> Tensor:
        """Multi-head self-attention of x (B, Q, D) with additive logit bias (B, heads, Q, Q) -> (B, Q, D): what
        nn.MultiheadAttention(x, x, x, attn_mask=bias.flatten(0, 1), need_weights=False) computes, with the same
        dropout draw (one `dropout` of the (B, heads, Q, Q) weights, in training)."""
        b, q, d = x.shape
        h = self.num_heads
        mha = self.attention
        qkv = F.linear(x, mha.in_proj_weight, mha.in_proj_bias).view(b, q, 3, h, d // h).permute(2, 0, 3, 1, 4)
        query, key, value = qkv.flatten(1, 2).unbind(0)  # (B heads, Q, D / heads)
        logits = torch.baddbmm(bias.flatten(0, 1), query, key.transpose(1, 2), alpha=(d // h) ** -0.5)
        weights = F.dropout(logits.softmax(-1), self.dropout, self.training)
        out = torch.bmm(weights, value).view(b, h, q, d // h).transpose(1, 2).reshape(b, q, d)
        return mha.out_proj(out)


def sample_points(box_code: Tensor, offsets: Tensor) -> Tensor:
    """3D sampling points of each box: centre + R(yaw) (o ⊙ (l, w, h)).

    box_code (B, Q, 10) metric code; offsets (B, Q, M, 3) in box units, box frame (x along the length).
    Returns (B, Q, M, 3) metres, LiDAR frame.
    """
    centers, sizes, yaws, _ = decode_boxes(box_code)
    extent = torch.stack([sizes[..., 1], sizes[..., 0], sizes[..., 2]], dim=-1)  # (l, w, h) on the box's x, y, z
    local = offsets * extent[:, :, None]
    c, s = yaws.cos()[:, :, None], yaws.sin()[:, :, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return centers[:, :, None] + torch.stack([x, y, local[..., 2]], dim=-1)


def sample_one_view(feature_maps: Sequence[Tensor], strides: Sequence[int], points: Tensor, lidar2img: Tensor,
                    image_hw: Sequence[int], level_weights: Tensor, num_groups: int,
                    table: Tensor | None = None) -> Tensor:  # fmt: skip
    """Bilinear features of each point in the first camera that sees it, weighted over the levels.

    feature_maps: L x (B, N, D, H_l, W_l); strides: L pixel strides; points (B, Q, G, P, 3) metres;
    lidar2img (B, N, 3, 4); image_hw (H, W); level_weights (B, Q, G, P, L) (zero where no camera sees a point is
    applied here); table: `feature_table(feature_maps, num_groups)` when the caller built it (the detector builds
    it once per forward for every layer), None to build it here. Group g reads channels [g D/G, (g+1) D/G).
    Returns (B, Q, G, P, D/G).

    One weighted gather (`WeightedGather`, an embedding bag) reads every point's 4 bilinear neighbours on every
    level from a channels-last table of all the levels (`feature_table`), the level weights folded into the
    neighbours' weights (`view_taps`): no per-level dense volume or sample.
    """
    b, q, g, p, _ = points.shape
    if table is None:
        table = feature_table(feature_maps, num_groups)
    level_hw = [tuple(f.shape[-2:]) for f in feature_maps]
    rows, weights = view_taps(level_hw, strides, points, lidar2img, image_hw, level_weights, lidar2img.shape[1])
    return WeightedGather.apply(table, rows, weights.to(table.dtype)).view(b, q, g, p, -1)


def view_taps(level_hw: Sequence[tuple[int, int]], strides: Sequence[int], points: Tensor, lidar2img: Tensor,
              image_hw: Sequence[int], level_weights: Tensor, table_cameras: int,
              first_camera: int = 0) -> tuple[Tensor, Tensor]:  # fmt: skip
    """The rows of a `feature_table` and their weights that `sample_one_view` sums, for a table over
    `table_cameras` cameras per sample of which lidar2img's N are cameras first_camera .. first_camera + N - 1
    (one frame's cameras inside a table of all T frames: table_cameras = T N, first_camera = t N).

    level_hw: L x (H_l, W_l); points (B, Q, G, P, 3) metres; lidar2img (B, N, 3, 4); level_weights (B, Q, G, P, L).
    Returns rows (B Q G P, 4 L) int64 and weights (B Q G P, 4 L): each point's 4 bilinear neighbours on every level
    in the first camera that sees it, weighted by its level weight (all zero where no camera sees it).
    grid_sample's rule (align_corners=False, zeros outside): level pixel (i, j) of stride s has its centre at
    image pixel ((j + 0.5) s, (i + 0.5) s).
    """
    b, q, g, p, _ = points.shape
    uv, valid = project(points.reshape(b, q, g * p, 3), lidar2img, image_hw)  # (B, N, Q, GP, 2), (B, N, Q, GP)
    view = valid.to(torch.uint8).argmax(dim=1)  # (B, Q, GP): the first camera that sees the point (0 if none)
    seen = valid.any(dim=1)
    uv = uv.gather(1, view[:, None, :, :, None].expand(b, 1, q, g * p, 2))[:, 0]  # (B, Q, GP, 2)
    weights = level_weights * seen.reshape(b, q, g, p, 1).to(level_weights.dtype)
    u, v = uv.reshape(-1, 2).unbind(-1)  # (B Q G P,) pixels, float32 under autocast too
    batch = torch.arange(b, device=view.device)[:, None, None] * table_cameras
    camera = (batch + first_camera + view).reshape(-1)  # (B Q G P,) b table_cameras + first_camera + n
    group = torch.arange(g, device=view.device).repeat_interleave(p).repeat(b * q)  # (B Q G P,)
    taps, tap_weights, first_row = [], [], 0
    for level, ((h, w), stride) in enumerate(zip(level_hw, strides)):
        index, weight = bilinear_taps(u / stride - 0.5, v / stride - 0.5, h, w)  # (B Q G P, 4)
        taps.append((first_row + camera * (h * w))[:, None] + index)
        tap_weights.append(weight * weights[..., level].reshape(-1, 1))
        first_row += b * table_cameras * h * w
    return torch.cat(taps, 1) * g + group[:, None], torch.cat(tap_weights, 1)


class WeightedGather(torch.autograd.Function):
    """apply(table (R, C), rows (M, T) int64, weights (M, T)) -> (M, C) = Σ_t weights[m, t] table[rows[m, t]].

    The forward is F.embedding_bag(mode="sum"); the backward is written out because embedding_bag's sorts the
    M T rows first (its dense backward), which costs more than scattering them: the table's gradient is one
    index_add_ of the weighted output gradients, the weights' one gather of the table rows.
    """

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, weights: Tensor) -> Tensor:
        ctx.save_for_backward(table, rows, weights)
        return F.embedding_bag(rows, table, mode="sum", per_sample_weights=weights)

    @staticmethod
    def backward(ctx, grad: Tensor):
        table, rows, weights = ctx.saved_tensors
        grad_table = grad_weights = None
        if ctx.needs_input_grad[0]:
            spread = (weights[..., None] * grad[:, None]).flatten(0, 1)  # (M T, C)
            grad_table = torch.zeros_like(table).index_add_(0, rows.flatten(), spread)
        if ctx.needs_input_grad[2]:
            grad_weights = (F.embedding(rows, table) * grad[:, None]).sum(-1)
        return grad_table, None, grad_weights


def feature_table(feature_maps: Sequence[Tensor], num_groups: int) -> Tensor:
    """L x (B, N, D, H_l, W_l) -> (Σ_l B N H_l W_l G, D/G): the levels channels-last, one row per (level, b,
    camera, pixel, group), stacked in level order.

    A copy of every feature map that autograd keeps for backward where it is gathered from: built once per
    forward and handed to every decoder layer and frame (SparseBEVDetector.decode), autograd saves it once;
    built per layer and frame it would be saved num_layers x T times (about 4.1 GiB in float32 for the R50
    8-frame detector at 256 x 704; bench/sparsebev_table.py)."""
    rows = [f.permute(0, 1, 3, 4, 2).reshape(-1, f.shape[2] // num_groups) for f in feature_maps]
    return torch.cat(rows)


class AdaptiveSampling(nn.Module):
    """forward(queries (B, Q, D), box_code (B, Q, 10) metric, feature_maps, lidar2img (B, T N, 3, 4), image_hw,
    time_diff (B, T) seconds or None) -> (B, Q, G, T P, D/G) sampled features, frame-major along T P.

    Frames (SparseBEV's `SparseBEVSampling`): the T frames' cameras are stacked frame-major in the N axis of
    feature_maps and lidar2img (index t N + n), each frame's lidar2img taking keyframe-LiDAR points into that
    frame's image (ego motion included). The offsets and level weights are shared by every frame; in frame t,
    whose images are time_diff[:, t] seconds older than the keyframe, each point moves back along the box's
    velocity, xy - v Δt, before it is projected. The velocity is the input box's, detached, as in SparseBEV.
    """

    def __init__(self, embed_dims: int, strides: Sequence[int], num_groups: int = 4, num_points: int = 4):
        super().__init__()
        if embed_dims % num_groups:
            raise ValueError(f"embed_dims ({embed_dims}) must divide by num_groups ({num_groups})")
        self.strides, self.num_groups, self.num_points = tuple(strides), num_groups, num_points
        self.sampling_offset = nn.Linear(embed_dims, num_groups * num_points * 3)
        self.scale_weights = nn.Linear(embed_dims, num_groups * num_points * len(self.strides))
        nn.init.zeros_(self.sampling_offset.weight)
        nn.init.uniform_(self.sampling_offset.bias, -0.5, 0.5)

    def forward(self, queries: Tensor, box_code: Tensor, feature_maps: Sequence[Tensor], lidar2img: Tensor,
                image_hw: Sequence[int], time_diff: Tensor | None = None,
                table: Tensor | None = None) -> Tensor:  # fmt: skip
        b, q = queries.shape[:2]
        g, p, num_levels = self.num_groups, self.num_points, len(self.strides)
        offsets = self.sampling_offset(queries).view(b, q, g * p, 3)
        points = sample_points(box_code, offsets).view(b, q, g, p, 3)
        weights = self.scale_weights(queries).view(b, q, g, p, num_levels).softmax(dim=-1)
        if table is None:  # on its own, the layer builds its own table (in the detector: once per forward)
            table = feature_table(feature_maps, g)
        if time_diff is None:
            return sample_one_view(feature_maps, self.strides, points, lidar2img, image_hw, weights, g, table)
        frames = time_diff.shape[1]
        cameras = lidar2img.shape[1] // frames
        if cameras * frames != lidar2img.shape[1]:
            raise ValueError(f"lidar2img has {lidar2img.shape[1]} cameras, not a multiple of the {frames} frames "
                             "of time_diff")  # fmt: skip
        velocity = box_code[..., 8:10].detach()  # (B, Q, 2) m/s
        level_hw = [tuple(f.shape[-2:]) for f in feature_maps]
        rows, tap_weights = [], []
        for t in range(frames):  # every frame's taps into the one table of all T N cameras, one gather
            shift = velocity * time_diff[:, t, None, None].to(velocity.dtype)  # (B, Q, 2) metres
            moved = torch.cat([points[..., :2] - shift[:, :, None, None], points[..., 2:]], dim=-1)
            cams = slice(t * cameras, (t + 1) * cameras)
            r, w = view_taps(level_hw, self.strides, moved, lidar2img[:, cams], image_hw, weights, frames * cameras,
                             t * cameras)  # fmt: skip
            rows.append(r)
            tap_weights.append(w)
        out = WeightedGather.apply(table, torch.cat(rows), torch.cat(tap_weights).to(table.dtype))
        return out.view(frames, b, q, g, p, -1).permute(1, 2, 3, 0, 4, 5).reshape(b, q, g, frames * p, -1)


class AdaptiveMixing(nn.Module):
    """forward(sampled (B, Q, G, P, C) with C = D/G, queries (B, Q, D)) -> (B, Q, D) = q + mixed."""

    def __init__(self, embed_dims: int, in_points: int, num_groups: int = 4, out_points: int = 128):
        super().__init__()
        self.num_groups, self.in_points, self.out_points = num_groups, in_points, out_points
        self.channels = embed_dims // num_groups
        self.m_size = self.channels * self.channels
        self.s_size = in_points * out_points
        self.parameter_generator = nn.Linear(embed_dims, num_groups * (self.m_size + self.s_size))
        self.out_proj = nn.Linear(self.channels * out_points * num_groups, embed_dims)
        nn.init.zeros_(self.parameter_generator.weight)

    def forward(self, sampled: Tensor, queries: Tensor) -> Tensor:
        b, q, g, p, c = sampled.shape
        if (g, p, c) != (self.num_groups, self.in_points, self.channels):
            raise ValueError(f"sampled features {tuple(sampled.shape)}: expected (B, Q, {self.num_groups}, "
                             f"{self.in_points}, {self.channels})")  # fmt: skip
        params = self.parameter_generator(queries).reshape(b * q, g, -1)
        m, s = params.split([self.m_size, self.s_size], dim=-1)
        m = m.reshape(b * q, g, c, c)
        s = s.reshape(b * q, g, self.out_points, p)
        x = sampled.reshape(b * q, g, p, c)
        x = F.relu(F.layer_norm(x @ m, x.shape[-2:]))  # channel mixing, normalised over (points, channels)
        x = F.relu(F.layer_norm(s @ x, (self.out_points, c)))  # point mixing
        return queries + self.out_proj(x.reshape(b, q, -1))


class FFN(nn.Module):
    """mmcv's FFN: x + Dropout(Linear(Dropout(ReLU(Linear(x)))))."""

    def __init__(self, embed_dims: int, hidden_dims: int, dropout: float = 0.1):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(embed_dims, hidden_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                    nn.Linear(hidden_dims, embed_dims), nn.Dropout(dropout))  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class SparseBEVLayer(nn.Module):
    """One refinement step; see the module docstring.

    forward(queries (B, Q, D), box (B, Q, 10) query code, feature_maps [L x (B, T N, D, H_l, W_l)],
            lidar2img (B, T N, 3, 4), image_hw, blocked (Q, Q) bool or None, interact: callable(queries,
            centers (B, Q, 3) metres) -> queries, or None, time_diff (B, T) seconds or None for one frame,
            table: `feature_table(feature_maps, num_groups)`, built once by the caller for every layer, or None
            to build it here)
      -> (queries (B, Q, D), logits (B, Q, C), box (B, Q, 10) query code, refined).

    With T = num_frames > 1 frames the mixing sees T P points per group, and the regression's velocity is a
    displacement over the gap to the previous frame, divided by that gap (time_diff[:, 1]) into m/s, as SparseBEV
    does; with one frame it is m/s directly.
    """

    def __init__(self, embed_dims: int, strides: Sequence[int], pc_range: Sequence[float], num_classes: int = 10,
                 num_heads: int = 8, attn_dropout: float = 0.1, num_groups: int = 4, num_points: int = 4,
                 mixing_out_points: int = 128, ffn_dims: int = 512, ffn_dropout: float = 0.1,
                 code_size: int = 10, num_frames: int = 1):  # fmt: skip
        super().__init__()
        self.pc_range, self.num_frames = tuple(pc_range), num_frames
        d = embed_dims
        self.position_encoder = nn.Sequential(nn.Linear(3, d), nn.LayerNorm(d), nn.ReLU(inplace=True),
                                              nn.Linear(d, d), nn.LayerNorm(d), nn.ReLU(inplace=True))  # fmt: skip
        self.self_attn = ScaleAdaptiveSelfAttention(d, num_heads, attn_dropout)
        self.sampling = AdaptiveSampling(d, strides, num_groups, num_points)
        self.mixing = AdaptiveMixing(d, num_points * num_frames, num_groups, mixing_out_points)
        self.ffn = FFN(d, ffn_dims, ffn_dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        cls = []
        for _ in range(2):
            cls += [nn.Linear(d, d), nn.LayerNorm(d), nn.ReLU(inplace=True)]
        self.cls_branch = nn.Sequential(*cls, nn.Linear(d, num_classes))
        self.reg_branch = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d),
                                        nn.ReLU(inplace=True), nn.Linear(d, code_size))  # fmt: skip
        nn.init.constant_(self.cls_branch[-1].bias, -math.log((1 - PRIOR_PROB) / PRIOR_PROB))

    def forward(self, queries: Tensor, box: Tensor, feature_maps: Sequence[Tensor], lidar2img: Tensor,
                image_hw: Sequence[int], blocked: Tensor | None = None, interact=None,
                time_diff: Tensor | None = None, table: Tensor | None = None):  # fmt: skip
        frames = 1 if time_diff is None else time_diff.shape[1]
        if frames != self.num_frames:
            raise ValueError(f"this layer was built for {self.num_frames} frame(s), got time_diff for {frames}")
        metric = to_metric_code(box, self.pc_range)
        queries = queries + self.position_encoder(box[..., :3])
        queries = self.norm1(self.self_attn(queries, metric[..., :2], blocked))
        if interact is not None:
            queries = interact(queries, metric[..., :3])
        sampled = self.sampling(queries, metric, feature_maps, lidar2img, image_hw, time_diff, table)
        queries = self.norm2(self.mixing(sampled, queries))
        queries = self.norm3(self.ffn(queries))
        logits = self.cls_branch(queries)
        delta = self.reg_branch(queries)
        velocity = delta[..., 8:10]
        if frames > 1:  # a displacement over the gap to the previous frame; gaps under 10 us (padding) count 1 s
            gap = time_diff[:, 1].to(delta.dtype)
            velocity = velocity / torch.where(gap < 1e-5, torch.ones_like(gap), gap)[:, None, None]
        refined = torch.cat([torch.sigmoid(delta[..., :3] + inverse_sigmoid(box[..., :3])), delta[..., 3:8],
                             velocity, delta[..., 10:]], dim=-1)  # fmt: skip
        return queries, logits, refined
