"""A pre-training's image backbone and FPN as an mmdetection checkpoint (`sqs export-weights`).

    meta = export_pretrained("runs/demo/pretrain/KEY", "sqs_r101.pth")             # a detector's key names
    meta = export_pretrained("runs/demo/pretrain/KEY", "sqs_r101.pth", "img_")     # GaussianFormer's, SparseBEV's

The key maps and the checkpoint layout are sqs/model/backbone_weights.py's (`save_mmdet`).
"""

from __future__ import annotations

from pathlib import Path

from sqs.infer.export import read_pretrained
from sqs.model.backbone_weights import save_mmdet
from sqs.model.image_encoder import ImageEncoder


def export_pretrained(folder, out, key_prefix: str = "") -> dict:
    """A pretrain stage's output folder (model.pt + config.json) -> an mmdet checkpoint at `out` with the
    pre-trained backbone and FPN. With key_prefix "" the keys are a detector's (`backbone.*`, `neck.*`: mmdet's
    `init_cfg=dict(type="Pretrained", prefix="backbone.")`, SparseBEV's `load_from` with
    `revise_keys=[("backbone", "img_backbone")]`); with "img_" they are GaussianFormer's BEVSegmentor's and
    SparseBEV's own (`img_backbone.*`, `img_neck.*`), for a plain `load_from`. Returns the meta written."""
    state, cfg, _ = read_pretrained(folder)
    encoder = ImageEncoder(cfg.depth, cfg.embed_dims, cfg.fpn_strides, cfg.backbone_norm, cfg.frozen_stages,
                           cfg.backbone_style, False, cfg.dcn_stages, cfg.deform_groups)  # fmt: skip
    encoder.load_encoder(state, str(Path(folder) / "model.pt"))
    meta = {"source": str(folder), "written_by": "sqs export-weights",
            "note": "SQS pre-trained image backbone + FPN; load with mmdet's ResNet / FPN of `backbone` / `neck`"}
    return save_mmdet(encoder.backbone, encoder.fpn, out, meta, cfg.backbone_norm, key_prefix)
