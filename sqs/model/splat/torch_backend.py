"""Pure-PyTorch tiled rasterizer: the reference backend, on CPU and CUDA.

How it works (gsplat's compositing rules, re-organised for a vectorised CPU):

1. Bin (tiles.py): every visible (image, Gaussian) entry goes into the depth-sorted list of each tile it can
   reach, lists padded to blocks of `depth_batch` slots. Here each block becomes a "slab": its Gaussians'
   parameters, means relative to the tile centre, laid out (parameter, slot) for unit-stride reads.
2. Sweep: tiles are processed a chunk at a time, one block per tile per round. A round is a dense
   (tiles, pixels, Gaussians) array of alphas; the transmittance T is a cumulative product along the
   Gaussian axis seeded with each pixel's T from the previous round, so the products are taken in exactly
   the sequential order gsplat's kernel uses. A pixel is finished at the first Gaussian that would bring T
   to <= 1e-4 (that one excluded); a tile leaves the sweep once all its pixels are finished or its list is
   exhausted (the CPU analogue of gsplat's early exit).
3. Backward: a custom autograd.Function repeats the sweep, recomputing alpha and T instead of storing them,
   and reduces the per-pixel gradients to per-(tile, Gaussian) sums with small matrix products; they are
   scattered into the per-entry table once per slot, never once per pixel.

Memory: the slabs (one row of 6 + F numbers per (tile, Gaussian)), per-pixel outputs, and one round's
temporaries, which `chunk` bounds; nothing per (pixel, Gaussian) pair is kept for the backward.
"""

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..precision import full_precision
from .project import ALPHA_THRESHOLD, Projection
from .tiles import TileBins, bin_gaussians, tile_offsets

ALPHA_MAX = 0.999  # gsplat's clamp; keeps 1 / (1 - alpha) <= 1000 in the backward
TRANSMITTANCE_MIN = 1e-4  # a pixel stops before the Gaussian that would bring T to <= this
MIN_EXPONENT = -30.0  # exp(-sigma) is evaluated no lower than e^-30 (~1e-13, far below the 1/255 threshold)

TILE_SIZE = 8  # pixels per tile side
DEPTH_BATCH = 32  # Gaussians taken from each tile's list per round
CHUNK = 1 << 16  # (tiles x pixels x Gaussians) per round on CPU: its temporaries stay in a core's L2 cache
CHUNK_CUDA = 1 << 24  # on a GPU, few large rounds (kernel launches, not caches, are the cost there)

# Columns of the per-entry table handed to the rasterizer: mean (pixels), conic (a, b, c), opacity,
# then F features (colour channels, then depth).
MX, MY, CA, CB, CC, OPA = range(6)
FEAT = 6
# In a slab the conic rows hold -a/2, -b, -c/2, so that -sigma = dx (NA dx + NB dy) + NC dy².
NA, NB, NC = CA, CB, CC


def _below(value: float, dtype: torch.dtype) -> float:
    """The largest `dtype` number below `value`: `x > _below(v)` is `x >= v` for x of that dtype."""
    v = torch.tensor(value, dtype=dtype)
    return torch.nextafter(v, torch.zeros_like(v)).item()


def _build_slabs(table: Tensor, bins: TileBins) -> Tensor:
    """(E, 6 + F) entry table -> (num_blocks, 6 + F, K) slabs; padding slots are transparent (opacity 0)."""
    k = bins.depth_batch
    valid = bins.slots >= 0
    rows = table[bins.slots.clamp_min(0)] * valid[:, None].to(table.dtype)
    slabs = rows.view(-1, k, table.shape[1]).transpose(1, 2).contiguous()
    block_tile = torch.repeat_interleave(torch.arange(bins.num_tiles, device=table.device), bins.num_blocks)
    cx, cy = bins.tile_centres(block_tile, table.dtype)
    slabs[:, MX] -= cx[:, None]
    slabs[:, MY] -= cy[:, None]
    slabs[:, NA] *= -0.5
    slabs[:, NB] *= -1.0
    slabs[:, NC] *= -0.5
    return slabs


class _Round:
    """One round of a sweep: `rows` (A,) of the chunk, each with its block `slab` (A, 6 + F, K).

    alpha (A, P, K) clamped and thresholded (alpha_raw = o exp(-sigma), when clamping can happen, else the
    same tensor); factors (A, P, K + 1) = [T_in, 1 - alpha_0, ...] and trans its cumulative product:
    trans[..., k] is T before Gaussian k, trans[..., k + 1] after it; weights (A, P, K) = alpha T where the
    Gaussian is composited, else 0. Pixels that finish in this round: stop_a, stop_p (n,) and
    stop_keep (n, K), True for the Gaussians they still composite.
    """

    __slots__ = ("rows", "blocks", "slab", "alpha", "alpha_raw", "factors", "trans", "weights",
                 "stop_a", "stop_p", "stop_keep")  # fmt: skip


class _Sweep:
    """Front-to-back sweep over the lists of a chunk of A0 tiles, one block per tile per round.

    Iterating yields one _Round per round and keeps each pixel's running T (0 once it is finished);
    afterwards `final_trans` (A0, P) holds every pixel's final T.
    """

    def __init__(self, slabs: Tensor, bins: TileBins, tiles: Tensor, width: int, height: int, clamp: bool):
        self.slabs, self.clamp = slabs, clamp
        self.first, self.count = bins.first_block[tiles], bins.num_blocks[tiles]
        off_x, off_y = tile_offsets(bins.tile_size, slabs.dtype, slabs.device)
        self.off_x, self.off_y = off_x[:, None], off_y[:, None]  # (P, 1)
        self.threshold = _below(ALPHA_THRESHOLD, slabs.dtype)
        self.one = torch.ones((), dtype=slabs.dtype, device=slabs.device)
        # Pixels of border tiles that fall outside the image start finished (T = 0), as in gsplat.
        cx, cy = bins.tile_centres(tiles, slabs.dtype)
        inside = (cx[:, None] + off_x < width) & (cy[:, None] + off_y < height)
        self.trans = inside.to(slabs.dtype)  # (A0, P) running T, 0 = finished
        self.final_trans = torch.ones_like(self.trans)

    def __iter__(self):
        rows = torch.arange(self.first.numel(), device=self.first.device)
        step = 0
        while rows.numel():
            rnd = _Round()
            rnd.rows, rnd.blocks = rows, self.first[rows] + step
            rnd.slab = self.slabs[rnd.blocks]
            trans_in = self.trans[rows]
            self._composite(rnd, trans_in)

            trans_end = rnd.trans[..., -1]  # (A, P) T after the round, before the stop rule
            stopped = trans_end <= TRANSMITTANCE_MIN
            rnd.stop_a, rnd.stop_p = (stopped & (trans_in > 0)).nonzero(as_tuple=True)
            if rnd.stop_a.numel():
                # Pixels finishing here keep the Gaussians before the first that takes T to <= the minimum.
                a, p = rnd.stop_a, rnd.stop_p
                rnd.stop_keep = rnd.trans[a, p, 1:] > TRANSMITTANCE_MIN
                rnd.weights[a, p] *= rnd.stop_keep
                self.final_trans[rows[a], p] = rnd.trans[a, p, rnd.stop_keep.sum(-1)]
            trans_end = trans_end.masked_fill(stopped, 0.0)
            self.trans[rows] = trans_end
            yield rnd

            step += 1
            rows = rows[(trans_end > 0).any(1) & (self.count[rows] > step)]
        running = self.trans > 0
        self.final_trans[running] = self.trans[running]

    def _composite(self, rnd: _Round, trans_in: Tensor) -> None:
        """Alpha, transmittance and weights of the round; trans_in (A, P) is T before it."""
        slab = rnd.slab[:, None]  # (A, 1, 6 + F, K): rows broadcast over pixels
        dx = slab[..., MX, :] - self.off_x  # (A, P, K) mean - pixel centre
        dy = slab[..., MY, :] - self.off_y
        alpha = dx * slab[..., NA, :]  # built in place: -sigma, then o exp(-sigma)
        alpha.addcmul_(dy, slab[..., NB, :]).mul_(dx)
        alpha.addcmul_(dy.square_(), slab[..., NC, :])
        # Far from a Gaussian exp(-sigma) would underflow into subnormal floats, which x86 handles ~100x
        # slower; any alpha below e^-30 is skipped by the threshold anyway, so clamping changes nothing.
        alpha.clamp_(min=MIN_EXPONENT).exp_().mul_(slab[..., OPA, :])
        rnd.alpha_raw = alpha
        if self.clamp:  # only when some opacity exceeds the clamp
            rnd.alpha_raw = alpha.clone()
            alpha.clamp_(max=ALPHA_MAX)
        torch.threshold_(alpha, self.threshold, 0.0)  # alpha < 1/255: skipped at that pixel
        a, p, k = alpha.shape
        factors = alpha.new_empty(a, p, k + 1)
        factors[..., 0] = trans_in
        torch.sub(self.one, alpha, out=factors[..., 1:])
        trans = torch.cumprod(factors, dim=-1)
        # alpha T_before = T_before - T_after, both from the same product (|error| <= eps * T).
        rnd.alpha, rnd.factors, rnd.trans = alpha, factors, trans
        rnd.weights = trans[..., :-1] - trans[..., 1:]


def _chunks(bins: TileBins, chunk: int) -> list[Tensor]:
    """Non-empty tiles in chunks of similar list length (longest first), each a (A0,) int64 tensor."""
    tiles_per_chunk = max(1, chunk // (bins.tile_size**2 * bins.depth_batch))
    busy = torch.nonzero(bins.num_blocks).squeeze(1)
    busy = busy[torch.argsort(bins.num_blocks[busy], descending=True, stable=True)]
    return list(busy.split(tiles_per_chunk))


def _tiles_to_image(x: Tensor, bins: TileBins, width: int, height: int) -> Tensor:
    """(num_tiles, P, ...) -> (num_images, height, width, ...)."""
    s, tail = bins.tile_size, x.shape[2:]
    x = x.reshape(bins.num_images, bins.tiles_y, bins.tiles_x, s, s, *tail).transpose(2, 3)
    return x.reshape(bins.num_images, bins.tiles_y * s, bins.tiles_x * s, *tail)[:, :height, :width]


def _image_to_tiles(x: Tensor, bins: TileBins) -> Tensor:
    """(num_images, height, width, ...) -> (num_tiles, P, ...), zero-padded to whole tiles."""
    s, tail = bins.tile_size, x.shape[3:]
    full = x.new_zeros(bins.num_images, bins.tiles_y * s, bins.tiles_x * s, *tail)
    full[:, : x.shape[1], : x.shape[2]] = x
    full = full.reshape(bins.num_images, bins.tiles_y, s, bins.tiles_x, s, *tail).transpose(2, 3)
    return full.reshape(bins.num_tiles, s * s, *tail)


class _RasterizeTiles(torch.autograd.Function):
    """table (E, 6 + F) -> features (I, H, W, F) = sum of f alpha T, and final transmittance T (I, H, W)."""

    @staticmethod
    @full_precision
    def forward(ctx, table: Tensor, bins: TileBins, width: int, height: int, chunk: int):
        num_feat, pix = table.shape[1] - FEAT, bins.tile_size**2
        slabs = _build_slabs(table, bins)
        clamp = bool(table.shape[0]) and bool(table[:, OPA].max() > ALPHA_MAX)
        feats = table.new_zeros(bins.num_tiles, pix, num_feat)
        final = table.new_ones(bins.num_tiles, pix)
        chunks = _chunks(bins, chunk)
        for tiles in chunks:
            sweep = _Sweep(slabs, bins, tiles, width, height, clamp)
            acc = table.new_zeros(tiles.numel(), pix, num_feat)
            for rnd in sweep:
                acc.index_add_(0, rnd.rows, torch.bmm(rnd.weights, rnd.slab[:, FEAT:].transpose(1, 2)))
            feats[tiles] = acc
            final[tiles] = sweep.final_trans
        ctx.save_for_backward(slabs, feats, final)
        ctx.bins, ctx.width, ctx.height, ctx.chunks, ctx.clamp = bins, width, height, chunks, clamp
        ctx.table_shape = table.shape
        return _tiles_to_image(feats, bins, width, height), _tiles_to_image(final, bins, width, height)

    @staticmethod
    @once_differentiable
    @full_precision  # the sweep is recomputed in the forward's precision, whatever autocast says at backward
    def backward(ctx, grad_feats: Tensor, grad_trans: Tensor):
        slabs, feats, final = ctx.saved_tensors
        bins = ctx.bins
        g_feat = _image_to_tiles(grad_feats, bins)  # (num_tiles, P, F)
        # With h_k = sum_ch g_ch f_k,ch and rest = sum_ch g_ch F_ch + g_T T_final (per pixel),
        # dL/dalpha_k = T_k h_k - (rest - sum_{j <= k} w_j h_j) / (1 - alpha_k): one front-to-back sweep
        # carries gap = sum_{j < k} w_j h_j - rest from round to round.
        rest = (g_feat * feats).sum(-1) + _image_to_tiles(grad_trans, bins) * final  # (num_tiles, P)
        x, y = tile_offsets(bins.tile_size, slabs.dtype, slabs.device)
        pixel_moments = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y])  # (6, P)
        grad_slabs = torch.zeros_like(slabs)

        for tiles in ctx.chunks:
            sweep = _Sweep(slabs, bins, tiles, ctx.width, ctx.height, ctx.clamp)
            g_c = g_feat[tiles]  # (A0, P, F)
            g_ct = g_c.transpose(1, 2).contiguous()  # (A0, F, P)
            gap = -rest[tiles]  # (A0, P)
            for rnd in sweep:
                rows = rnd.rows
                h = torch.bmm(g_c[rows], rnd.slab[:, FEAT:])  # (A, P, K)
                run = rnd.weights * h
                run[..., 0] += gap[rows]
                run = torch.cumsum(run, dim=-1)  # sum_{j <= k} w_j h_j - rest
                gap[rows] = run[..., -1]
                d_alpha = run.div_(rnd.factors[..., 1:]).addcmul_(rnd.trans[..., :-1], h)
                s = d_alpha.mul_(rnd.alpha)  # -dL/dsigma (alpha = o exp(-sigma)); 0 where skipped
                if ctx.clamp:  # clamped alphas pass no gradient to sigma and opacity (as in gsplat)
                    s.mul_(rnd.alpha_raw <= ALPHA_MAX)
                if rnd.stop_a.numel():  # finished pixels: nothing after the stop, and nothing later
                    s[rnd.stop_a, rnd.stop_p] *= rnd.stop_keep
                    gap[rows[rnd.stop_a], rnd.stop_p] = 0.0
                mom = torch.matmul(pixel_moments, s)  # (A, 6, K)
                grad_slabs[rnd.blocks] = _slab_grads(rnd.slab, mom, torch.bmm(g_ct[rows], rnd.weights))

        valid = bins.slots >= 0
        per_slot = grad_slabs.transpose(1, 2).reshape(-1, slabs.shape[1])[valid]
        grad_table = slabs.new_zeros(ctx.table_shape).index_add_(0, bins.slots[valid], per_slot)
        return grad_table, None, None, None, None


def _slab_grads(slab: Tensor, mom: Tensor, g_feat: Tensor) -> Tensor:
    """Gradients w.r.t. the table columns of one round's slots, (A, 6 + F, K).

    slab (A, 6 + F, K); mom (A, 6, K): sums over the tile's pixels of s * (1, x, y, x², xy, y²), with
    s = -dL/dsigma and (x, y) the pixel centre relative to the tile centre; g_feat (A, F, K): dL/dfeature.
    """
    mx, my = slab[:, MX], slab[:, MY]  # tile-centre-relative means
    a, b, c, opa = -2.0 * slab[:, NA], -slab[:, NB], -2.0 * slab[:, NC], slab[:, OPA]
    s0, sx, sy, sxx, sxy, syy = mom.unbind(1)
    # Sums of s d and s d d' with d = mean - pixel, expanded from the moments.
    s_dx = mx * s0 - sx
    s_dy = my * s0 - sy
    s_dxx = mx * mx * s0 - 2 * mx * sx + sxx
    s_dxy = mx * my * s0 - mx * sy - my * sx + sxy
    s_dyy = my * my * s0 - 2 * my * sy + syy
    geometry = [
        -(a * s_dx + b * s_dy),  # dL/dmean_x
        -(b * s_dx + c * s_dy),  # dL/dmean_y
        -0.5 * s_dxx,  # dL/da
        -s_dxy,  # dL/db
        -0.5 * s_dyy,  # dL/dc
        s0 / torch.where(opa > 0, opa, torch.ones_like(opa)),  # dL/do (alpha = o G; padding has o = 0)
    ]
    return torch.cat([torch.stack(geometry, dim=1), g_feat], dim=1)


def rasterize_torch(
    proj: Projection,
    opacities: Tensor,
    colors: Tensor,
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
    depth_batch: int = DEPTH_BATCH,
    chunk: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Composite projected Gaussians front to back, tile by tile.

    proj: Projection with leading dims (B, C, G); opacities (B, G); colors (B, C, G, 3) per-camera colours.
    Returns features (B, C, H, W, 4) = sum over Gaussians of (r, g, b, z) alpha T, un-normalised, and the
    final transmittance T (B, C, H, W). Independent of tile_size, depth_batch and chunk (the bound on a
    round's size, default CHUNK on CPU and CHUNK_CUDA on CUDA) up to rounding.
    """
    b, c, g = proj.visible.shape
    idx = torch.nonzero(proj.visible.reshape(-1)).squeeze(1)  # visible entries of the (B, C, G) grid
    opa = opacities[:, None, :].expand(b, c, g).reshape(-1)[idx]
    means2d, conics = proj.means2d.reshape(-1, 2)[idx], proj.conics.reshape(-1, 3)[idx]
    depths = proj.depths.reshape(-1)[idx]
    table = torch.cat(
        [means2d, conics, opa[:, None], colors.reshape(-1, colors.shape[-1])[idx], depths[:, None]], dim=1
    )
    bins = bin_gaussians(
        means2d.detach(), conics.detach(), opa.detach(), proj.radii.reshape(-1, 2)[idx], depths.detach(),
        idx // g, b * c, width, height, tile_size, depth_batch,
    )  # fmt: skip
    chunk = chunk or (CHUNK_CUDA if table.is_cuda else CHUNK)
    feats, trans = _RasterizeTiles.apply(table, bins, width, height, chunk)
    return feats.reshape(b, c, height, width, -1), trans.reshape(b, c, height, width)
