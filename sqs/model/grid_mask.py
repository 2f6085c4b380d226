"""GridMask: SparseBEV's image-level regularisation (MCG-NJU/SparseBEV `models/utils.py`, `GridMask(ratio=0.5,
prob=0.7)`, applied in `models/sparsebev.py` `extract_img_feat` to every normalised image before the backbone).

In training, with probability `prob`, one mask is drawn for the whole batch (every camera of every frame of every
sample, as SparseBEV masks its (B N T, 3, H, W) batch in one call) and multiplied into the normalised images; a
masked pixel becomes 0, the dataset's mean colour. The mask is built on a canvas 1.5x the image in each axis and
its centre cut out:

    d ~ U{2, ..., H - 1}       the grid's period, pixels (drawn against the height, used on both axes)
    l = min(max(int(d * ratio + 0.5), 1), d - 1)
    s_y, s_x ~ U{0, ..., d - 1}
    a canvas row r is a band row if s_y <= r < s_y + d * (1.5H // d) and (r - s_y) mod d < l; columns alike

and a pixel is kept where its row or its column is a band, so what is zeroed is a grid of (d - l) x (d - l)
squares, about (1 - ratio)^2 of the image. (SparseBEV's version keeps GridMask's `mode=1` inversion and has no
rotation.) In eval mode, or with prob 0, it is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class GridDraw:
    """One draw of the grid: period d and the band offsets (s_y, s_x), pixels of the 1.5x canvas."""

    period: int
    start_y: int
    start_x: int


def draw_grid(height: int, generator: torch.Generator | None = None) -> GridDraw:
    """SparseBEV's draws for an image `height` pixels high (at least 3)."""
    if height < 3:
        raise ValueError(f"grid mask: the image must be at least 3 pixels high, got {height}")
    d = int(torch.randint(2, height, (), generator=generator))
    start = torch.randint(0, d, (2,), generator=generator)
    return GridDraw(d, int(start[0]), int(start[1]))


def _bands(length: int, canvas: int, period: int, band: int, start: int) -> Tensor:
    """(length,) bool: which of the `length` central pixels of a `canvas`-long axis lie on a band."""
    r = torch.arange(canvas)
    on = (r >= start) & ((r - start) % period < band) & ((r - start) // period < canvas // period)
    offset = (canvas - length) // 2
    return on[offset : offset + length]


def grid_mask(height: int, width: int, ratio: float, draw: GridDraw) -> Tensor:
    """(height, width) float mask, 1 = kept, 0 = masked, for one draw."""
    d = draw.period
    band = min(max(int(d * ratio + 0.5), 1), d - 1)
    rows = _bands(height, int(1.5 * height), d, band, draw.start_y)
    cols = _bands(width, int(1.5 * width), d, band, draw.start_x)
    return (rows[:, None] | cols[None, :]).float()


class GridMask(nn.Module):
    """forward(x (M, C, H, W) normalised images) -> x, masked in training with probability `prob` (one mask for
    all M images); unchanged in eval mode. Draws from torch's global generator, which the training loop seeds
    per step (sqs/train/loop.py), so a run masks the same way every time."""

    def __init__(self, ratio: float = 0.5, prob: float = 0.7):
        super().__init__()
        if not 0.0 <= prob <= 1.0 or not 0.0 < ratio < 1.0:
            raise ValueError(f"grid mask: expected prob in [0, 1] and ratio in (0, 1), got {prob}, {ratio}")
        self.ratio, self.prob = ratio, prob

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.prob == 0.0 or float(torch.rand(())) >= self.prob:
            return x
        h, w = x.shape[-2:]
        mask = grid_mask(h, w, self.ratio, draw_grid(h)).to(x.device, x.dtype)
        return x * mask

    def extra_repr(self) -> str:
        return f"ratio={self.ratio}, prob={self.prob}"
