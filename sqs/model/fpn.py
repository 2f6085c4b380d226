"""Feature pyramid network: backbone levels C2..C5 -> 4 (or more) levels of width D.

Strides are a parameter. The paper's FPN outputs strides 4/8/16/32, built from C2..C5 (Implementation
Details of the paper). GaussianFormer's (`config/_base_/model.py`: mmdet FPN, `start_level=1`,
`add_extra_convs="on_output"`, `relu_before_extra_convs=True`) outputs 8/16/32/64: C3..C5 plus one extra level
made by a stride-2 3x3 conv on the ReLU of the stride-32 output. Any run of doubling strides from 4 upwards
works the same way: levels up to 32 come from the backbone, the rest are extra convs.

Layout follows mmdet: a 1x1 lateral conv per backbone level, top-down nearest-neighbour upsampling to the finer
level's size and addition, then a 3x3 output conv per level; convs have biases and Xavier-uniform weights.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

BACKBONE_STRIDES = (4, 8, 16, 32)  # C2, C3, C4, C5
PAPER_STRIDES = (4, 8, 16, 32)
GAUSSIANFORMER_STRIDES = (8, 16, 32, 64)


def check_strides(strides: Sequence[int]) -> tuple[int, ...]:
    """Strides must double from level to level and start at a backbone stride (4, 8, 16 or 32)."""
    strides = tuple(int(s) for s in strides)
    doubling = all(b == 2 * a for a, b in zip(strides, strides[1:]))
    if not strides or strides[0] not in BACKBONE_STRIDES or not doubling:
        raise ValueError(f"fpn strides: expected doubling strides starting at one of {BACKBONE_STRIDES}, "
                         f"e.g. {PAPER_STRIDES} or {GAUSSIANFORMER_STRIDES}; got {strides}")  # fmt: skip
    return strides


class FPN(nn.Module):
    """Multi-scale features of equal width.

    Args:
        in_channels: channels of the backbone's C2, C3, C4, C5 (e.g. ResNet.out_channels).
        out_channels: D, the width of every output level.
        strides: output strides, e.g. (4, 8, 16, 32) (paper) or (8, 16, 32, 64) (GaussianFormer).

    forward([C2, C3, C4, C5]) -> list of len(strides) tensors (B, D, H_l, W_l), finest first, where H_l is
    the size of the backbone level of that stride, or half (rounded up) of the previous level for extras.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, strides: Sequence[int] = PAPER_STRIDES):
        super().__init__()
        self.strides = check_strides(strides)
        if len(in_channels) != len(BACKBONE_STRIDES):
            raise ValueError(f"in_channels: expected the 4 channel counts of C2..C5, got {tuple(in_channels)}")
        self.first = BACKBONE_STRIDES.index(self.strides[0])  # index of the first backbone level used
        used = [c for c, s in zip(in_channels, BACKBONE_STRIDES) if s in self.strides]
        num_extra = len(self.strides) - len(used)
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in used)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in used)
        self.extra_convs = nn.ModuleList(
            nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1) for _ in range(num_extra)
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: Sequence[Tensor]) -> list[Tensor]:
        feats = list(feats)[self.first : self.first + len(self.lateral_convs)]
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, feats)]
        for i in range(len(laterals) - 1, 0, -1):  # top-down: coarse into fine
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                              mode="nearest")  # fmt: skip
        outs = [conv(x) for conv, x in zip(self.fpn_convs, laterals)]
        for conv in self.extra_convs:
            outs.append(conv(F.relu(outs[-1])))
        return outs
