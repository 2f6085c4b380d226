"""ResNet-18/34/50/101 image backbone in plain torch, with torchvision's parameter names.

The modules are named exactly as in torchvision's `resnet{18,34,50,101}` (`conv1`, `bn1`, `layer1.0.conv1`,
`layer2.0.downsample.0`, ...), which are also mmdetection's `ResNet` names (no deep stem, no average-pool
downsampling) under a detector's `backbone.` prefix. Checkpoints of either load through
sqs/model/backbone_weights.py, whose key maps are written out there.

Options, as in GaussianFormer's and SQS's configs (docs/reference-model.md §2.1):
- `norm="frozen"` replaces every BatchNorm by `FrozenBatchNorm2d` (fixed statistics and affine: mmdet's
  `norm_cfg=dict(requires_grad=False)` with `norm_eval=True`); `norm="batch"` trains ordinary BatchNorm;
  `norm="batch_eval"` trains BatchNorm's scale and shift with the running statistics fixed (every BatchNorm stays
  in eval mode, also in training: mmdet's `norm_cfg=dict(requires_grad=True)` with `norm_eval=True`, SparseBEV's
  `configs/r50_nuimg_704x256.py`).
- `frozen_stages=k` stops gradients into the stem and `layer1..layerk` and keeps their BatchNorm in eval mode.
  0 freezes nothing. (mmdet counts differently: its -1 is our 0, its 0 freezes the stem alone, its k >= 1 is
  our k.)
- `style="caffe"` puts a bottleneck's stride on its first 1x1 conv, as in the caffe-style checkpoints
  (FCOS3D's R101 that GaussianFormer and SQS start from); `"pytorch"` (torchvision) puts it on the 3x3 conv.
  Both have the same parameter shapes.
- `dcn_stages=(False, False, True, True)` makes the 3x3 conv of every bottleneck in stages 3 and 4 a modulated
  deformable convolution (DCNv2, sqs/model/deform_conv.py), as mmdet's `dcn=dict(type="DCNv2", deform_groups=1,
  fallback_on_stride=False), stage_with_dcn=(False, False, True, True)` in FCOS3D's and GaussianFormer's R101.
  Its keys are `layerI.J.conv2.weight` (as before) plus `layerI.J.conv2.conv_offset.weight/.bias`.
- `grad_checkpoint=True` recomputes each residual block in backward (mmdet's `with_cp`), for paper-size inputs.

Checkpoints load through sqs/model/backbone_weights.py (`load_backbone`), which maps keys explicitly and refuses
a checkpoint whose DCN layout or style disagrees with the network's.
"""

from __future__ import annotations


import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from sqs.model.deform_conv import ModulatedDeformConv2dPack

# depth -> (block type, blocks per stage), as torchvision and mmdet define them.
ARCHITECTURES = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}
NORMS = ("batch", "frozen", "batch_eval")
NO_DCN = (False, False, False, False)
FCOS3D_DCN = (False, False, True, True)  # mmdet's stage_with_dcn of FCOS3D's / GaussianFormer's R101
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
        # scale and shift computed in the buffers' float32, applied in the input's dtype: float32 buffers would
        # promote a bfloat16 / float16 activation under autocast back to float32 (twice the memory downstream).
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.to(x.dtype)[None, :, None, None] + shift.to(x.dtype)[None, :, None, None]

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

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str, style: str, dcn: bool = False,
                 deform_groups: int = 1):  # fmt: skip
        super().__init__()
        del style  # only bottlenecks differ between the styles
        if dcn:
            raise ValueError("dcn_stages: deformable convolutions are for bottleneck ResNets (depth 50 / 101)")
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

    def __init__(self, inplanes: int, planes: int, stride: int, norm: str, style: str, dcn: bool = False,
                 deform_groups: int = 1):  # fmt: skip
        super().__init__()
        out_channels = planes * self.expansion
        stride_1x1, stride_3x3 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, stride=stride_1x1, bias=False)
        self.bn1 = _norm_layer(norm, planes)
        if dcn:
            self.conv2 = ModulatedDeformConv2dPack(planes, planes, 3, stride=stride_3x3, padding=1,
                                                   deform_groups=deform_groups)  # fmt: skip
        else:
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
        norm: "batch" (trained BatchNorm2d), "frozen" (FrozenBatchNorm2d) or "batch_eval" (BatchNorm2d whose
            affine trains and whose statistics stay fixed: eval mode whatever the model's mode).
        frozen_stages: 0..4; k > 0 freezes the stem and layer1..layerk (no gradients, BatchNorm in eval mode).
        style: "pytorch" (stride on the 3x3 conv) or "caffe" (stride on the first 1x1 conv of a bottleneck).
        dcn_stages: per stage (layer1..4), whether its bottlenecks' 3x3 convs are DCNv2; deform_groups: theirs.
        grad_checkpoint: recompute each residual block during backward to save activation memory.

    forward(images (B, 3, H, W), normalised) -> list of 4 tensors (B, out_channels[i], ~H/s, ~W/s) for
    s = 4, 8, 16, 32 (each stride-2 step rounds the size up).
    """

    def __init__(self, depth: int = 50, norm: str = "batch", frozen_stages: int = 0, style: str = "pytorch",
                 grad_checkpoint: bool = False, dcn_stages: tuple[bool, ...] = NO_DCN,
                 deform_groups: int = 1):  # fmt: skip
        super().__init__()
        if depth not in ARCHITECTURES:
            raise ValueError(f"depth: expected one of {sorted(ARCHITECTURES)}, got {depth}")
        if norm not in NORMS:
            raise ValueError(f"norm: expected one of {NORMS}, got {norm!r}")
        if style not in STYLES:
            raise ValueError(f"style: expected one of {STYLES}, got {style!r}")
        if not 0 <= frozen_stages <= 4:
            raise ValueError(f"frozen_stages: expected 0 (none) .. 4 (all), got {frozen_stages}")
        dcn_stages = tuple(bool(d) for d in dcn_stages)
        if len(dcn_stages) != 4:
            raise ValueError(f"dcn_stages: expected 4 booleans (layer1..layer4), got {dcn_stages}")
        kind, blocks = ARCHITECTURES[depth]
        if kind == "basic" and any(dcn_stages):
            raise ValueError(f"dcn_stages: deformable convolutions need a bottleneck ResNet (50 / 101), not {depth}")
        block = BasicBlock if kind == "basic" else Bottleneck
        self.depth, self.norm, self.frozen_stages, self.grad_checkpoint = depth, norm, frozen_stages, grad_checkpoint
        self.style, self.dcn_stages = style, dcn_stages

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
                layer.append(block(inplanes, planes, stride if i == 0 else 1, norm, style, dcn_stages[stage],
                                   deform_groups))  # fmt: skip
                inplanes = planes * block.expansion
            self.add_module(f"layer{stage + 1}", nn.Sequential(*layer))
            channels.append(inplanes)
        self.out_channels: tuple[int, ...] = tuple(channels)
        self._init_weights()
        self._freeze()

    def _init_weights(self) -> None:
        # torchvision's initialisation; pre-trained weights usually replace it. A DCN's offset branch stays at
        # zero (mmcv's), so a fresh DCN samples the regular grid.
        for m in self.modules():
            if isinstance(m, ModulatedDeformConv2dPack):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.Conv2d) and not any(m is d.conv_offset for d in self._deform_convs()):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _deform_convs(self) -> list[ModulatedDeformConv2dPack]:
        return [m for m in self.modules() if isinstance(m, ModulatedDeformConv2dPack)]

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
        # Frozen stages keep their BatchNorm statistics fixed, as mmdet's _freeze_stages does; with norm_eval
        # every BatchNorm does (mmdet's ResNet.train), while its weight and bias still get gradients.
        for module in self._frozen_modules():
            module.eval()
        if mode and self.norm == "batch_eval":
            for module in self.modules():
                if isinstance(module, nn.BatchNorm2d):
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
