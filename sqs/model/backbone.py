"""ResNet-18/34/50/101 image backbone in plain torch, with torchvision's parameter names.

The modules are named exactly as in torchvision's `resnet{18,34,50,101}` (`conv1`, `bn1`, `layer1.0.conv1`,
`layer2.0.downsample.0`, ...), so a torchvision state dict loads with `strict=True` once its ImageNet
classifier (`fc.*`) is dropped (`from_torchvision`). mmdetection's `ResNet` (no deep stem, no average-pool
downsampling) uses the same names under a `backbone.` prefix, so its checkpoints load through `from_mmdet`.

Options, as in GaussianFormer's and SQS's configs (docs/reference-model.md §2.1):
- `norm="frozen"` replaces every BatchNorm by `FrozenBatchNorm2d` (fixed statistics and affine: mmdet's
  `norm_cfg=dict(requires_grad=False)` with `norm_eval=True`); `norm="batch"` trains ordinary BatchNorm.
- `frozen_stages=k` stops gradients into the stem and `layer1..layerk` and keeps their BatchNorm in eval mode.
  0 freezes nothing. (mmdet counts differently: its -1 is our 0, its 0 freezes the stem alone, its k >= 1 is
  our k.)
- `style="caffe"` puts a bottleneck's stride on its first 1x1 conv, as in the caffe-style checkpoints
  (FCOS3D's R101 that GaussianFormer and SQS start from); `"pytorch"` (torchvision) puts it on the 3x3 conv.
  Both have the same parameter shapes.
- `grad_checkpoint=True` recomputes each residual block in backward (mmdet's `with_cp`), for paper-size inputs.

Departure: GaussianFormer's R101 has deformable convolutions (DCNv2) in stages 3 and 4; there is no DCN here, so
`from_mmdet` drops the `conv_offset` weights of such a checkpoint and the conv runs as a plain 3x3 conv.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

# depth -> (block type, blocks per stage), as torchvision and mmdet define them.
ARCHITECTURES = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}
NORMS = ("batch", "frozen")
STYLES = ("pytorch", "caffe")


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters (all buffers, none trained).

    y = (x - running_mean) / sqrt(running_var + eps) * weight + bias. Its state dict has BatchNorm2d's keys
    except `num_batches_tracked`, which is ignored on load, so BatchNorm checkpoints load strictly.
    """

    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                              error_msgs):  # fmt: skip
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                                      error_msgs)  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]

    def extra_repr(self) -> str:
        return f"{self.weight.shape[0]}, eps={self.eps}"


def _norm_layer(kind: str, channels: int) -> nn.Module:
    return FrozenBatchNorm2d(channels) if kind == "frozen" else nn.BatchNorm2d(channels)


def _downsample(in_channels: int, out_channels: int, stride: int, norm: str) -> nn.Sequential:
    """The projection shortcut: 1x1 conv + norm, named `downsample.0` / `downsample.1` like torchvision."""
    conv = nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False)
    return nn.Sequential(conv, _norm_layer(norm, out_channels))


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual (ResNet-18/34). Output channels = planes."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str, style: str):
        super().__init__()
        del style  # only bottlenecks differ between the styles
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = _norm_layer(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = _norm_layer(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(inplanes, planes, stride, norm) if stride != 1 or inplanes != planes else None

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3, 1x1 expand, with a residual (ResNet-50/101). Output channels = 4 * planes."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str, style: str):
        super().__init__()
        out_channels = planes * self.expansion
        stride_1x1, stride_3x3 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, stride=stride_1x1, bias=False)
        self.bn1 = _norm_layer(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride_3x3, padding=1, bias=False)
        self.bn2 = _norm_layer(norm, planes)
        self.conv3 = nn.Conv2d(planes, out_channels, 1, bias=False)
        self.bn3 = _norm_layer(norm, out_channels)
        self.relu = nn.ReLU(inplace=True)
        needs_projection = stride != 1 or inplanes != out_channels
        self.downsample = _downsample(inplanes, out_channels, stride, norm) if needs_projection else None

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet trunk without the classifier: images -> [C2, C3, C4, C5] at strides 4, 8, 16, 32.

    Args:
        depth: 18, 34, 50 or 101.
        norm: "batch" (trained BatchNorm2d) or "frozen" (FrozenBatchNorm2d).
        frozen_stages: 0..4; k > 0 freezes the stem and layer1..layerk (no gradients, BatchNorm in eval mode).
        style: "pytorch" (stride on the 3x3 conv) or "caffe" (stride on the first 1x1 conv of a bottleneck).
        grad_checkpoint: recompute each residual block during backward to save activation memory.

    forward(images (B, 3, H, W), normalised) -> list of 4 tensors (B, out_channels[i], ~H/s, ~W/s) for
    s = 4, 8, 16, 32 (each stride-2 step rounds the size up).
    """

    def __init__(self, depth: int = 50, norm: str = "batch", frozen_stages: int = 0, style: str = "pytorch",
                 grad_checkpoint: bool = False):  # fmt: skip
        super().__init__()
        if depth not in ARCHITECTURES:
            raise ValueError(f"depth: expected one of {sorted(ARCHITECTURES)}, got {depth}")
        if norm not in NORMS:
            raise ValueError(f"norm: expected one of {NORMS}, got {norm!r}")
        if style not in STYLES:
            raise ValueError(f"style: expected one of {STYLES}, got {style!r}")
        if not 0 <= frozen_stages <= 4:
            raise ValueError(f"frozen_stages: expected 0 (none) .. 4 (all), got {frozen_stages}")
        kind, blocks = ARCHITECTURES[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.depth, self.frozen_stages, self.grad_checkpoint = depth, frozen_stages, grad_checkpoint

        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = _norm_layer(norm, 64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        inplanes, channels = 64, []
        for stage, num_blocks in enumerate(blocks):
            planes = 64 * 2**stage
            stride = 1 if stage == 0 else 2
            layer = []
            for i in range(num_blocks):
                layer.append(block(inplanes, planes, stride if i == 0 else 1, norm, style))
                inplanes = planes * block.expansion
            self.add_module(f"layer{stage + 1}", nn.Sequential(*layer))
            channels.append(inplanes)
        self.out_channels: tuple[int, ...] = tuple(channels)
        self._init_weights()
        self._freeze()

    def _init_weights(self) -> None:
        # torchvision's initialisation; pre-trained weights usually replace it.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages == 0:
            return []
        return [self.conv1, self.bn1] + [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]

    def _freeze(self) -> None:
        for module in self._frozen_modules():
            for p in module.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> ResNet:
        super().train(mode)
        # Frozen stages keep their BatchNorm statistics fixed, as mmdet's _freeze_stages does.
        for module in self._frozen_modules():
            module.eval()
        return self

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        outs = []
        for stage in range(1, 5):
            for block in getattr(self, f"layer{stage}"):
                if self.grad_checkpoint and self.training and x.requires_grad:
                    x = torch.utils.checkpoint.checkpoint(block, x, use_reentrant=False)
                else:
                    x = block(x)
            outs.append(x)
        return outs


def from_torchvision(state_dict: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], list[str]]:
    """Map a torchvision ResNet state dict onto `ResNet`: the names are identical; the classifier is dropped.

    Returns (the state dict to load with `strict=True`, the dropped keys: `fc.weight`, `fc.bias`).
    """
    kept = {k: v for k, v in state_dict.items() if not k.startswith("fc.")}
    dropped = [k for k in state_dict if k.startswith("fc.")]
    return kept, dropped


def from_mmdet(checkpoint: Mapping, prefix: str = "backbone.") -> tuple[dict[str, Tensor], list[str]]:
    """Map an mmdetection / mmdetection3d checkpoint's ResNet onto `ResNet`.

    mmdet's ResNet (`mmdet/models/backbones/resnet.py`, `deep_stem=False`, `avg_down=False`) names its layers
    `conv1`, `bn1` (norm layers are `bn` + index), `layerI.J.conv1..3`, `bn1..3` and `layerI.J.downsample.0/1`,
    exactly torchvision's names, under the detector's `backbone.` prefix (GaussianFormer's segmentor uses
    `img_backbone.`: pass it as `prefix`). The map therefore:
      1. unwraps `checkpoint["state_dict"]` when present (mmengine's checkpoint format);
      2. keeps the keys that start with `prefix` and strips it (the neck, heads, `meta` and so on are dropped);
      3. drops DCN offset branches (`...conv2.conv_offset.weight/bias`): no DCN here, the 3x3 conv keeps its
         weight;
      4. drops `fc.*` (an ImageNet classifier, in backbone-only checkpoints).
    Returns (the state dict to load with `strict=True`, every dropped key, in checkpoint order).
    """
    state_dict = checkpoint.get("state_dict", checkpoint)
    kept, dropped = {}, []
    for key, value in state_dict.items():
        name = key[len(prefix) :] if key.startswith(prefix) else None
        if name is None or ".conv_offset." in name or name.startswith("fc."):
            dropped.append(key)
        else:
            kept[name] = value
    return kept, dropped
