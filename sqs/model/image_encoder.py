"""The image encoder every model here shares: ImageNet normalisation -> ResNet -> FPN.

    encoder = ImageEncoder(depth=18, embed_dims=64, fpn_strides=(4, 8, 16, 32))
    levels = encoder.encode_images(images)   # (B, N, H, W, 3) RGB -> [L x (B, N, D, H_l, W_l)], finest first

The pre-training network (pretrainer.SQSPretrainer, and through it the occupancy model) and the detector
(detector.SparseBEVDetector) are ImageEncoders: they build it first (so a seed gives the same backbone and FPN
weights in every model) and keep its `backbone.*` / `fpn.*` parameter names, which is the layout of the
export's backbone.pt (sqs/infer/export.py) and what `load_encoder` reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from sqs.model.backbone import NO_DCN, ResNet
from sqs.model.fpn import FPN

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB, of images in [0, 1]
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """backbone (ResNet of `depth`, `backbone_norm`, `frozen_stages`, `backbone_style`, `grad_checkpoint`,
    `dcn_stages`, `deform_groups`; see sqs/model/backbone.py) and fpn (`embed_dims` wide at `fpn_strides`, its
    levels past stride 32 made by `fpn_extra`, "conv" or "pool"; sqs/model/fpn.py), with the ImageNet
    normalisation of uint8 or [0, 1] RGB images in front."""

    def __init__(self, depth: int, embed_dims: int, fpn_strides: Sequence[int], backbone_norm: str = "frozen",
                 frozen_stages: int = 1, backbone_style: str = "pytorch", grad_checkpoint: bool = False,
                 dcn_stages: Sequence[bool] = NO_DCN, deform_groups: int = 1, fpn_extra: str = "conv"):  # fmt: skip
        super().__init__()
        self.backbone = ResNet(depth, backbone_norm, frozen_stages, backbone_style, grad_checkpoint,
                               tuple(dcn_stages), deform_groups)  # fmt: skip
        self.fpn = FPN(self.backbone.out_channels, embed_dims, fpn_strides, fpn_extra)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # A model that regularises its training images (the detector's GridMask, sqs/model/grid_mask.py) sets
        # this to a module applied to the normalised images; it holds no weights, so state dicts are unchanged.
        self.image_mask: nn.Module | None = None

    def normalise(self, images: Tensor) -> Tensor:
        """(B, N, H, W, 3) uint8 or [0, 1] float -> (B*N, 3, H, W) ImageNet-normalised, float32."""
        if images.dim() != 5 or images.shape[-1] != 3:
            raise ValueError(f"images: expected (B, N, H, W, 3) RGB, got {tuple(images.shape)}")
        x = images.flatten(0, 1).permute(0, 3, 1, 2).to(self.pixel_mean.dtype)
        if images.dtype == torch.uint8:
            x = x / 255.0
        return (x - self.pixel_mean) / self.pixel_std

    def encode_images(self, images: Tensor) -> list[Tensor]:
        """(B, N, H, W, 3) -> FPN levels [L x (B, N, D, H_l, W_l)], finest first; `image_mask`, where set, masks
        the normalised images (all B N of them at once) before the backbone."""
        b, n = images.shape[:2]
        x = self.normalise(images)
        if self.image_mask is not None:
            x = self.image_mask(x)
        levels = self.fpn(self.backbone(x))
        return [x.unflatten(0, (b, n)) for x in levels]

    def load_encoder(self, state: dict[str, Tensor], source: str, fpn_if_fits: bool = False) -> bool:
        """Load backbone + FPN weights from a state dict with `backbone.*` / `fpn.*` keys (a pre-trained
        model's, or the export's backbone.pt); other keys are ignored. The backbone must fit exactly; so must the
        FPN, unless `fpn_if_fits`, where an FPN of another width is left as initialised. Returns whether the FPN
        was loaded. Errors name `source` and what does not fit."""
        loaded_fpn = False
        for part in ("backbone", "fpn"):
            sub = {k[len(part) + 1:]: v for k, v in state.items() if k.startswith(part + ".")}
            if not sub:
                raise KeyError(f"{source}: no {part}.* weights")
            module = getattr(self, part)
            own = module.state_dict()
            bad = [k for k, v in sub.items() if k in own and own[k].shape != v.shape]
            if part == "fpn" and fpn_if_fits and (bad or set(sub) != set(own)):
                continue
            hint = "the ResNet depth, embed_dims and fpn_strides must match the pre-training's"
            if bad:
                raise ValueError(f"{source}: {part} weights do not fit this model's ({hint}); e.g. {bad[0]}: "
                                 f"{tuple(sub[bad[0]].shape)} vs {tuple(own[bad[0]].shape)}")  # fmt: skip
            try:
                module.load_state_dict(sub, strict=True)
            except RuntimeError as e:
                raise ValueError(f"{source}: {part} weights do not fit this model's ({hint}): {e}") from e
            loaded_fpn = loaded_fpn or part == "fpn"
        return loaded_fpn
