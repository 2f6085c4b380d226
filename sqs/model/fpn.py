"""Feature pyramid network: backbone levels C2..C5 -> 4 (or more) levels of width D.

Strides are a parameter. The paper's FPN outputs strides 4/8/16/32, built from C2..C5 (Implementation
Details of the paper; SparseBEV R50's `num_outs=4`). GaussianFormer's (`config/_base_/model.py`: mmdet FPN,
`start_level=1`, `add_extra_convs="on_output"`, `relu_before_extra_convs=True`, `num_outs=4`) outputs 8/16/32/64:
C3..C5 plus one extra level. Any run of doubling strides from 4 upwards works the same way: levels up to 32 come
from the backbone, the rest are extra levels, made one of two ways (mmdet's `mmdet/models/necks/fpn.py`):

- `extra="conv"` (`add_extra_convs="on_output"`, `relu_before_extra_convs=True`): a stride-2 3x3 conv per extra
  level; the first is applied to the stride-32 output as it is, each later one to the ReLU of the level before.
- `extra="pool"` (`add_extra_convs=False`, SparseBEV R101's `num_outs=5`): `max_pool2d(previous, 1, stride=2)`,
  every other pixel of the level before, no weights (so such an FPN has the 4-level FPN's parameters exactly).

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
EXTRA_LEVELS = ("conv", "pool")  # how levels past stride 32 are made (module docstring)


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
        extra: "conv" or "pool", how the levels past stride 32 are made (module docstring).

    forward([C2, C3, C4, C5]) -> list of len(strides) tensors (B, D, H_l, W_l), finest first, where H_l is
    the size of the backbone level of that stride, or half (rounded up) of the previous level for extras.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, strides: Sequence[int] = PAPER_STRIDES,
                 extra: str = "conv"):  # fmt: skip
        super().__init__()
        self.strides = check_strides(strides)
        if len(in_channels) != len(BACKBONE_STRIDES):
            raise ValueError(f"in_channels: expected the 4 channel counts of C2..C5, got {tuple(in_channels)}")
        if extra not in EXTRA_LEVELS:
            raise ValueError(f"fpn extra levels: expected one of {EXTRA_LEVELS}, got {extra!r}")
        self.extra = extra
        self.first = BACKBONE_STRIDES.index(self.strides[0])  # index of the first backbone level used
        used = [c for c, s in zip(in_channels, BACKBONE_STRIDES) if s in self.strides]
        self.num_extra = len(self.strides) - len(used)
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in used)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in used)
        self.extra_convs = nn.ModuleList(
            nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)
            for _ in range(self.num_extra if extra == "conv" else 0)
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
        for i in range(self.num_extra):
            outs.append(self._extra_level(i, outs[-1]))
        return outs

    def _extra_level(self, i: int, previous: Tensor) -> Tensor:
        """Extra level i (0 = the one after stride 32) from the level before it, (B, D, H, W) -> (B, D, ceil(H/2),
        ceil(W/2)). The ReLU only from the second conv on: the first reads the stride-32 output, which mmdet's
        `on_output` feeds it unrectified."""
        if self.extra == "pool":
            return F.max_pool2d(previous, 1, stride=2)
        return self.extra_convs[i](F.relu(previous) if i > 0 else previous)
