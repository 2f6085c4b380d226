"""Tile binning: which projected Gaussians can reach which square tile of pixels, front to back.

Each visible (image, Gaussian) entry is listed under every tile where its alpha can reach the 1/255
threshold at some pixel centre; a tile's list is sorted by camera-space depth (ties by entry order, as
gsplat's radix sort leaves them) and padded to whole blocks of `depth_batch` slots, so that one round of
the renderer gathers one block per tile. Dropping an entry from a tile it cannot reach changes nothing:
there its alpha is below the threshold at every pixel, and such a Gaussian is skipped.
"""

from dataclasses import dataclass

import torch
from torch import Tensor

from .project import ALPHA_THRESHOLD


@dataclass
class TileBins:
    """Depth-sorted Gaussian lists of all tiles of `num_images` images, in blocks of depth_batch slots.

    Tile t = (image * tiles_y + ty) * tiles_x + tx covers pixels [ty*s, ty*s + s) x [tx*s, tx*s + s), s =
    tile_size. Its list is blocks first_block[t] ... first_block[t] + num_blocks[t] - 1; block b holds slots
    b*depth_batch ... (b+1)*depth_batch - 1, each an entry index into the visible entries, -1 for padding.
    """

    tile_size: int
    tiles_x: int
    tiles_y: int
    num_images: int
    depth_batch: int
    slots: Tensor  # (num_blocks_total * depth_batch,) int64
    first_block: Tensor  # (num_tiles,) int64
    num_blocks: Tensor  # (num_tiles,) int64

    @property
    def num_tiles(self) -> int:
        return self.num_images * self.tiles_y * self.tiles_x

    def tile_centres(self, tiles: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Pixel coordinates (x, y) of the centres of `tiles` (int64, any shape)."""
        s = self.tile_size
        tx = tiles % self.tiles_x
        ty = (tiles % (self.tiles_x * self.tiles_y)) // self.tiles_x
        return (tx * s + 0.5 * s).to(dtype), (ty * s + 0.5 * s).to(dtype)


def min_sigma_over_box(conics: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Smallest sigma(d) = ½ dᵀ [[a, b], [b, c]] d over the box lo <= d <= hi (per row).

    conics (N, 3) positive definite; lo, hi (N, 2). Zero if the box holds d = 0; otherwise the minimum of a
    convex quadratic lies on the box's boundary: on each edge, the 1D minimiser clamped to the edge.
    """
    a, b, c = conics.unbind(-1)
    xl, yl = lo.unbind(-1)
    xh, yh = hi.unbind(-1)

    def sigma(dx, dy):
        return 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy

    best = []
    for x in (xl, xh):  # vertical edges: dx fixed, best dy = -b dx / c
        best.append(sigma(x, torch.minimum(torch.maximum(-b * x / c, yl), yh)))
    for y in (yl, yh):  # horizontal edges
        best.append(sigma(torch.minimum(torch.maximum(-b * y / a, xl), xh), y))
    inside = (xl <= 0) & (xh >= 0) & (yl <= 0) & (yh >= 0)
    return torch.where(inside, torch.zeros_like(a), torch.stack(best).amin(0))


@torch.no_grad()
def bin_gaussians(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    radii: Tensor,
    depths: Tensor,
    image_ids: Tensor,
    num_images: int,
    width: int,
    height: int,
    tile_size: int,
    depth_batch: int,
) -> TileBins:
    """List each entry under the tiles it can reach.

    means2d (E, 2) pixels, conics (E, 3), opacities (E,), radii (E, 2) int pixels (> 0 on an axis),
    depths (E,) metres, image_ids (E,) int64 in [0, num_images). Returns the TileBins of all images.
    """
    s, k = tile_size, depth_batch
    tiles_x, tiles_y = -(-width // s), -(-height // s)
    device = means2d.device
    lo = torch.floor((means2d - radii) / s)
    hi = torch.ceil((means2d + radii) / s)
    x0, x1 = lo[:, 0].clamp(0, tiles_x).long(), hi[:, 0].clamp(0, tiles_x).long()
    y0, y1 = lo[:, 1].clamp(0, tiles_y).long(), hi[:, 1].clamp(0, tiles_y).long()
    span_x = (x1 - x0).clamp_min(1)
    counts = (x1 - x0) * (y1 - y0)  # tiles in each entry's box

    # Expand in depth order; the stable sort by tile below keeps every list front to back.
    order = torch.argsort(depths, stable=True)
    per_entry = counts[order]
    entry = torch.repeat_interleave(order, per_entry)
    first = torch.cumsum(per_entry, 0) - per_entry
    local = torch.arange(entry.numel(), device=device) - torch.repeat_interleave(first, per_entry)
    tx = x0[entry] + local % span_x[entry]
    ty = y0[entry] + local // span_x[entry]

    # Keep a (tile, entry) pair only if alpha >= threshold somewhere on the tile's pixel centres; the
    # margin keeps pairs that rounding could put either side.
    px_lo = torch.stack([tx, ty], dim=-1).to(means2d.dtype) * s + 0.5
    d_lo = means2d[entry] - (px_lo + (s - 1))  # d = mean - pixel centre
    d_hi = means2d[entry] - px_lo
    reach = torch.log(opacities[entry] / ALPHA_THRESHOLD) + 1e-3
    keep = min_sigma_over_box(conics[entry], d_lo, d_hi) <= reach
    entry, tx, ty = entry[keep], tx[keep], ty[keep]

    tile = (image_ids[entry] * tiles_y + ty) * tiles_x + tx
    tile, perm = torch.sort(tile, stable=True)
    entry = entry[perm]

    num_tiles = num_images * tiles_y * tiles_x
    length = torch.bincount(tile, minlength=num_tiles)
    num_blocks = -(-length // k)
    first_block = torch.cumsum(num_blocks, 0) - num_blocks
    rank = torch.arange(tile.numel(), device=device) - (torch.cumsum(length, 0) - length)[tile]
    slots = torch.full((int(num_blocks.sum()) * k,), -1, dtype=torch.int64, device=device)
    slots[first_block[tile] * k + rank] = entry
    return TileBins(s, tiles_x, tiles_y, num_images, k, slots, first_block, num_blocks)


def tile_offsets(tile_size: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Pixel centres of a tile relative to its centre, row-major: (x, y), two (P,) tensors, P = tile_size²."""
    ramp = torch.arange(tile_size, dtype=dtype, device=device) + 0.5 - 0.5 * tile_size
    return ramp.repeat(tile_size), ramp.repeat_interleave(tile_size)

