"""A SparseBEV-style camera 3D detector: images -> ResNet + FPN -> box queries -> refining decoder -> boxes.

SparseBEV (MCG-NJU/SparseBEV, docs/reference-model.md §4) with this project's image encoder and, for SQS, its query
interaction (paper §3.5):

    images (B, N, H, W, 3) --ResNet+FPN--> L levels (B, N, D, H_l, W_l)
    Q box queries: a learnable box per query, initialised on a BEV grid (box_coder.grid_query_code), and one
        learnable content vector shared by all (SparseBEV's `label_enc.weight[num_classes]` + a 0 "not
        denoising" flag)
    num_layers x SparseBEVLayer (sqs/model/sparsebev.py), each predicting class logits and a refined box; the
        next layer starts from the *detached* refined box (SparseBEV); by default one layer's weights serve
        every step (SparseBEV: "params are shared across all decoder layers")
    with SQS: QueryInteraction (sqs/model/interaction.py) inside the layer, after self-attention, on the steps
        in `interaction.layers` (default: every step): each box query attends to the k exported Gaussian queries
        nearest its current centre. The paper does not say where; there the pre-trained geometry reaches the query
        before it chooses where to sample the images, and every step sees the refined centre's neighbourhood.
        Like the layer, one interaction module serves every step.

Training adds SparseBEV's query denoising: `denoising_groups` copies of the ground-truth boxes, centres jittered
by up to ±`dn_box_noise` x half their extent and labels flipped to a random class with probability
`dn_label_noise`, decoded beside the matching queries; their content is `label_enc(label)` with a 1 flag, and an
attention mask keeps the matching queries from seeing them and the groups from seeing each other. The loss
(sqs/train/detection_loss.py) asks each to recover its box.

Everything 3D is in the sample's LiDAR frame; boxes are SparseBEV's 10-number code (sqs/model/box_coder.py).
Configuration is plain data (`DetectorConfig`, sqs/model/detector_config.py, with `PRESETS`, the named ones).
Frames: `cfg.num_frames` T; with T > 1 the decoder samples every frame with SparseBEV's velocity warp
(sqs/model/sparsebev.py), and the caller hands in the T frames' images and cameras with their ages (forward).
Training augmentations live outside the network, in the fine-tuning's data (sqs/train/finetune_detection.py):
SparseBEV's image resize/crop/flip and BEV rotation/scale (sqs/train/detection_augment.py) and its colour
distortion (sqs/train/photometric.py); its GridMask is the network's, on the normalised images in training
(`grid_mask_prob`, sqs/model/grid_mask.py), as in SparseBEV's `extract_img_feat`. The backbone's BatchNorm is
SparseBEV's by default (`backbone_norm = "batch_eval"`: scale and shift trained, statistics fixed;
sqs/model/backbone.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sqs.model.box_coder import CODE_SIZE, decode_boxes, grid_query_code, to_metric_code, to_query_code
from sqs.model.deformable import lidar_to_image
from sqs.model.detector_config import DetectorConfig
from sqs.model.grid_mask import GridMask
from sqs.model.image_encoder import ImageEncoder
from sqs.model.interaction import PretrainedQueries, QueryInteractions
from sqs.model.sparsebev import SparseBEVLayer, feature_table


@dataclass
class Denoising:
    """The denoising queries' targets, for the loss: labels (B, M) int64 (the true class), boxes (B, M, 10) metric
    code (the true box), valid (B, M) bool (False for padding, where a sample has fewer boxes than the batch's
    largest), M = groups x the batch's largest box count."""

    labels: Tensor
    boxes: Tensor
    valid: Tensor


@dataclass
class DetectorOutput:
    """Per decoder step: logits (L, B, Q, C) and boxes (L, B, Q, 10) metric code (centre in metres), for the Q
    matching queries; dn_logits / dn_boxes (L, B, M, ...) and `denoising` for the denoising queries, or None."""

    logits: Tensor
    boxes: Tensor
    dn_logits: Tensor | None = None
    dn_boxes: Tensor | None = None
    denoising: Denoising | None = None


class SparseBEVDetector(ImageEncoder):
    """forward(images (B, N, H, W, 3) RGB uint8 or [0, 1] float, intrinsics (B, N, 3, 3), cam2lidar (B, N, 4, 4),
    targets: B dicts {"labels" (K,), "boxes" (K, 10) metric code} (for denoising, training only) or None,
    pretrained: PretrainedQueries (required when cfg.interaction.enabled), time_diff (B, T) seconds or None)
    -> DetectorOutput.

    Several frames (cfg.num_frames = T > 1): the N images are T frames' cameras, frame-major (index t C + c for C
    cameras, frame 0 the keyframe), each frame's cam2lidar taking that camera into the keyframe's LiDAR frame
    (ego motion included), and time_diff[:, t] the keyframe's time minus frame t's (0 for the keyframe).

    `predict(output)` turns the last step into boxes per sample; `encode_images` (the image encoder's,
    sqs/model/image_encoder.py) and `decode` split forward in two.
    """

    def __init__(self, cfg: DetectorConfig):
        super().__init__(cfg.depth, cfg.embed_dims, cfg.fpn_strides, cfg.backbone_norm, cfg.frozen_stages,
                         grad_checkpoint=cfg.grad_checkpoint, fpn_extra=cfg.fpn_extra)
        self.cfg = cfg
        if cfg.grid_mask_prob > 0:
            self.image_mask = GridMask(cfg.grid_mask_ratio, cfg.grid_mask_prob)
        self.init_boxes = nn.Parameter(grid_query_code(cfg.num_queries))  # (Q, 10) query code, learnable
        self.label_enc = nn.Embedding(cfg.num_classes + 1, cfg.embed_dims - 1)  # last row: "no class" content
        steps = 1 if cfg.share_layers else cfg.num_layers
        self.layers = nn.ModuleList(
            SparseBEVLayer(cfg.embed_dims, cfg.fpn_strides, cfg.pc_range, cfg.num_classes, cfg.num_heads,
                           cfg.attn_dropout, cfg.num_groups, cfg.num_points, cfg.mixing_out_points, cfg.ffn_dims,
                           cfg.ffn_dropout, CODE_SIZE, cfg.num_frames)  # fmt: skip
            for _ in range(steps)
        )
        self.interactions = QueryInteractions(cfg.interaction, cfg.embed_dims, cfg.num_layers)

    def layer(self, step: int) -> SparseBEVLayer:
        return self.layers[0 if self.cfg.share_layers else step]

    def forward(self, images: Tensor, intrinsics: Tensor, cam2lidar: Tensor, targets=None,
                pretrained: PretrainedQueries | None = None, time_diff: Tensor | None = None) -> DetectorOutput:
        b, n, h, w = images.shape[:4]
        if intrinsics.shape != (b, n, 3, 3) or cam2lidar.shape != (b, n, 4, 4):
            raise ValueError(f"intrinsics {tuple(intrinsics.shape)} / cam2lidar {tuple(cam2lidar.shape)}: expected "
                             f"({b}, {n}, 3, 3) / ({b}, {n}, 4, 4) to match images {tuple(images.shape)}")  # fmt: skip
        return self.decode(self.encode_images(images), intrinsics, cam2lidar, (h, w), targets, pretrained,
                           time_diff)  # fmt: skip

    def decode(self, feature_maps: list[Tensor], intrinsics: Tensor, cam2lidar: Tensor, image_hw, targets=None,
               pretrained: PretrainedQueries | None = None, time_diff: Tensor | None = None) -> DetectorOutput:
        """The decoder on given FPN levels; see forward."""
        cfg = self.cfg
        frames = 1 if time_diff is None else time_diff.shape[1]
        if frames != cfg.num_frames or intrinsics.shape[1] % frames:
            raise ValueError(f"this detector reads {cfg.num_frames} frame(s): got time_diff for {frames} and "
                             f"{intrinsics.shape[1]} images")  # fmt: skip
        if frames == 1:
            time_diff = None  # one frame: no warp, velocity regressed in m/s
        if cfg.interaction.enabled and pretrained is None:
            raise ValueError("this detector was built with the query interaction: pass the exported queries "
                             "(`pretrained`), or build it with interaction.enabled False")  # fmt: skip
        b = feature_maps[0].shape[0]
        dtype = feature_maps[0].dtype
        lidar2img = lidar_to_image(intrinsics, cam2lidar)  # float32 under autocast too (sqs/model/precision.py)
        boxes = self.init_boxes.to(dtype)[None].expand(b, -1, -1)
        content = torch.cat([self.label_enc.weight[cfg.num_classes], self.label_enc.weight.new_zeros(1)])
        queries = content.to(dtype)[None, None].expand(b, cfg.num_queries, -1)
        dn = self._denoising_queries(targets, b, dtype) if self.training and targets is not None else None
        blocked = None
        if dn is not None:
            dn_boxes, dn_queries, blocked, denoising = dn
            boxes, queries = torch.cat([dn_boxes, boxes], 1), torch.cat([dn_queries, queries], 1)
        if pretrained is not None:
            pretrained = pretrained.to(boxes.device, dtype)
        # The channels-last table every layer and frame samples from, built once: autograd saves one copy of the
        # feature maps for backward, not one per layer and frame (sparsebev.feature_table).
        table = feature_table(feature_maps, cfg.num_groups)
        logits_all, boxes_all = [], []
        for step in range(cfg.num_layers):
            here = self.interactions.at(step, pretrained)
            queries, logits, refined = self.layer(step)(queries, boxes, feature_maps, lidar2img, image_hw, blocked,
                                                        here, time_diff, table)  # fmt: skip
            logits_all.append(logits)
            boxes_all.append(to_metric_code(refined, cfg.pc_range))
            boxes = refined.detach()
        logits, boxes = torch.stack(logits_all), torch.stack(boxes_all)
        if dn is None:
            return DetectorOutput(logits, boxes)
        m = dn_boxes.shape[1]
        return DetectorOutput(logits[:, :, m:], boxes[:, :, m:], logits[:, :, :m], boxes[:, :, :m], denoising)

    def _denoising_queries(self, targets, b: int, dtype):
        """SparseBEV's `prepare_for_dn_input`: (boxes (B, M, 10) query code, queries (B, M, D), blocked
        (M + Q, M + Q) bool, Denoising), or None when there is nothing to denoise."""
        cfg = self.cfg
        groups = cfg.denoising_groups
        pad = max((len(t["labels"]) for t in targets), default=0)
        if groups <= 0 or pad == 0:
            return None
        device = self.init_boxes.device
        m, q = groups * pad, cfg.num_queries
        labels = torch.full((b, m), cfg.num_classes, dtype=torch.long, device=device)
        true_boxes = torch.zeros(b, m, CODE_SIZE, device=device, dtype=dtype)
        valid = torch.zeros(b, m, dtype=torch.bool, device=device)
        for i, t in enumerate(targets):
            k = len(t["labels"])
            for g in range(groups):
                labels[i, g * pad : g * pad + k] = t["labels"].to(device)
                true_boxes[i, g * pad : g * pad + k] = t["boxes"].to(device, dtype)
                valid[i, g * pad : g * pad + k] = True
        # Noise: the centre moves by up to dn_box_noise x half the box's extent along x (length) and y (width)
        # and z (height), as SparseBEV applies it to its (l, w, h)-ordered dims; the label may change.
        noisy = torch.nan_to_num(true_boxes.clone(), nan=0.0)  # unknown velocities start at 0
        _, sizes, _, _ = decode_boxes(noisy)
        extent = torch.stack([sizes[..., 1], sizes[..., 0], sizes[..., 2]], dim=-1)
        noisy[..., :3] += (torch.rand_like(extent) * 2 - 1) * extent / 2 * cfg.dn_box_noise
        noisy = to_query_code(noisy, cfg.pc_range)
        noisy[..., :3] = noisy[..., :3].clamp(0.0, 1.0)
        noisy_labels = labels.clone()
        flip = (torch.rand(b, m, device=device) < cfg.dn_label_noise) & valid
        noisy_labels[flip] = torch.randint(0, cfg.num_classes, (int(flip.sum()),), device=device)
        content = torch.cat([self.label_enc(noisy_labels), torch.ones(b, m, 1, device=device)], dim=-1)
        content = content * valid[..., None]  # padding queries carry nothing (SparseBEV: zero box and feature)
        noisy = noisy * valid[..., None]
        blocked = torch.zeros(m + q, m + q, dtype=torch.bool, device=device)
        blocked[m:, :m] = True  # matching queries must not see the answers
        for g in range(groups):
            rows = slice(g * pad, (g + 1) * pad)
            blocked[rows, :m] = True
            blocked[rows, rows] = False  # a group sees itself and the matching queries only
        return noisy.to(dtype), content.to(dtype), blocked, Denoising(labels, true_boxes, valid)

    @torch.no_grad()
    def predict(self, output: DetectorOutput) -> list[dict]:
        """SparseBEV's `NMSFreeCoder` on the last step: per sample the `max_detections` best (query, class) pairs by
        sigmoid score, kept if score > score_threshold and the centre is inside post_center_range.

        Returns B dicts of numpy-ready tensors (LiDAR frame): centers (K, 3) m, sizes (K, 3) w/l/h m, yaws (K,) rad,
        velocities (K, 2) m/s, scores (K,), labels (K,) int64.
        """
        cfg = self.cfg
        logits, boxes = output.logits[-1].float(), output.boxes[-1].float()
        lo, hi = boxes.new_tensor(cfg.post_center_range[:3]), boxes.new_tensor(cfg.post_center_range[3:])
        results = []
        for scores_qc, code in zip(logits.sigmoid(), boxes):
            k = min(cfg.max_detections, scores_qc.numel())
            scores, flat = scores_qc.flatten().topk(k)
            labels, query = flat % cfg.num_classes, flat // cfg.num_classes
            centers, sizes, yaws, velocities = decode_boxes(code[query])
            keep = (scores > cfg.score_threshold) & ((centers >= lo) & (centers <= hi)).all(-1)
            results.append({"centers": centers[keep], "sizes": sizes[keep], "yaws": yaws[keep],
                            "velocities": velocities[keep], "scores": scores[keep],
                            "labels": labels[keep]})  # fmt: skip
        return results
