"""Gaussian-to-voxel splatting: semantic Gaussians -> per-voxel class logits over the occupancy grid.

GaussianFormer's head (`gaussian_head.py` + its `local_aggregate` CUDA op, docs/reference-model.md §2.7) in plain,
differentiable torch. For every voxel centre p of the grid and every class c:

    logit[p, c] = Σ_g  opacity_g · exp(-½ (p - μ_g)ᵀ Σ_g⁻¹ (p - μ_g)) · sem_g[c]

summed over the Gaussians g whose box contains p's voxel: the axis-aligned cube of half-width
r_g = max(1, ceil(3 max(scale_g) / voxel_size)) voxels around the voxel of μ_g, clipped to the grid (GaussianFormer's
3σ rule on the largest scale; a cube, not the ellipsoid). r_g uses detached scales, as the CUDA op does; the
sum is differentiable in the means, scales, rotations, opacities and semantics. The logits are unnormalised
sums (non-negative under softplus semantics), fed to the loss as they are.

Channels follow the shard's SurroundOcc labels (sqs/data/surroundocc.py): channel 0 is "empty", channels 1..16 the
semantic classes. Two heads, as GaussianFormer's `with_empty` chooses:
- with the empty Gaussian (gs25600, `empty_gaussian=True`): the Gaussians carry 16 class scores (channels 1..16)
  and add nothing to "empty"; one extra "empty" Gaussian, mean (0, 0, -1) m, scales (100, 100, 8) m, identity
  rotation, opacity 1, adds `empty_scalar · exp(-½ ...)` to channel 0 of every voxel, with `empty_scalar`
  learnable (init 10). GaussianFormer's unsupervised "noise" channel (its label 0, masked from the loss and the
  metric) is not kept: an argmax could only pick it wrongly;
- without it (gs144000, `empty_gaussian=False`): the Gaussians' S class scores are the channels themselves, the
  empty class included, so the Gaussians predict it directly. gs144000's 18 are channel 0 empty, 1..16 the
  classes, and 17 GaussianFormer's noise channel (its label 0: never a target, it only competes in the softmax),
  its 18 channels in this project's order.

Covariance: Σ = R S² Rᵀ with R from the (w, x, y, z) quaternion, the renderer's and the decoder's convention
(gaussians.py); GaussianFormer's head uses Rᵀ S² R. One convention for every Gaussian of the project; a learned
rotation absorbs the transpose. Σ⁻¹ = R S⁻² Rᵀ in closed form (no matrix inverse).

Memory stays bounded: Gaussians are grouped by radius (one cube of offsets per radius), and each group is
processed in chunks of at most `pairs_per_chunk` (Gaussian, voxel) pairs, added in place into one (V, C)
accumulator; nothing per pair is kept for backward, which regenerates each chunk's pairs from the integer voxel
indices and their (n, O) weights (`_Splat`: each chunk is computed twice, as with activation checkpointing) and
differentiates them by hand, with batched matrix products over the gathered output gradient: no (pairs, C)
tensor goes through autograd in backward.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from sqs.data.surroundocc import GRID, POINT_CLOUD_RANGE, VOXEL_SIZE
from sqs.model.deformable import quat_to_rotmat
from sqs.model.gaussians import Gaussians
from sqs.model.precision import full_precision, full_precision_dtype

EMPTY_MEAN = (0.0, 0.0, -1.0)  # metres, GaussianFormer's empty Gaussian
EMPTY_SCALE = (100.0, 100.0, 8.0)
EMPTY_SCALAR_INIT = 10.0
SIGMA_RANGE = 3.0  # the box half-width in standard deviations
# Pairs per chunk: a chunk's (pairs, C) float32 tensors (~9 MB at C = 17) stay in cache between the ops that make
# and consume them; 2^20 pairs (~70 MB) ran the splatting's forward + backward about 1.8x slower on CPU. The sums
# do not depend on it (every voxel adds its pairs in the same order).
PAIRS_PER_CHUNK = 1 << 17


def inverse_covariance(scales: Tensor, quats: Tensor) -> Tensor:
    """Σ⁻¹ = R diag(1 / s²) Rᵀ: scales (..., 3) metres, quats (..., 4) unit w, x, y, z -> (..., 3, 3) m⁻²."""
    rot = quat_to_rotmat(quats)
    scaled = rot / scales.square()[..., None, :]
    # A broadcast sum, not `scaled @ rot.T`: elementwise ops stay float32 in a backward run under autocast,
    # where a matrix product would be recast to half precision.
    return (scaled[..., :, None, :] * rot[..., None, :, :]).sum(-1)


def voxel_radius(scales: Tensor, voxel_size: float) -> Tensor:
    """(..., 3) metres -> (...) int64 box half-width in voxels: max(1, ceil(3 max(s) / voxel_size))."""
    return torch.ceil(SIGMA_RANGE * scales.detach().amax(-1) / voxel_size).long().clamp_min(1)


def _cube(radius: int, grid: Sequence[int], device) -> Tensor:
    """(O, 3) int64 offsets of the cube of half-width `radius`, each axis clipped to what the grid can hold."""
    axes = [torch.arange(-min(radius, n - 1), min(radius, n - 1) + 1, device=device) for n in grid]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def flat_index(cells: Tensor, grid: Sequence[int]) -> Tensor:
    """(..., 3) int64 (x, y, z) -> (...) int64 (x * Y + y) * Z + z. Multiply-adds, not `cells @ strides`: CUDA
    has no integer matrix product (tests/test_cuda_ops.py)."""
    return (cells[..., 0] * grid[1] + cells[..., 1]) * grid[2] + cells[..., 2]


def _chunks(centre: Tensor, radius: Tensor, grid: tuple[int, ...], voxel_size: float, pairs_per_chunk: int):
    """The (Gaussian, voxel) pairs, chunk by chunk, from integers only (no gradients, cheap to redo).

    centre (G, 3) int64 voxel of each mean; radius (G,) int64. Gaussians of one radius share one cube of O
    offsets; a chunk is n of them with n x O <= pairs_per_chunk (at least one). Yields (rows (n,) Gaussian ids,
    offsets (O, 3) metres, flat (n, O) voxel ids, valid (n, O) inside the grid; invalid pairs point at voxel 0).
    """
    for r in radius.unique().tolist():
        members = (radius == r).nonzero().squeeze(1)
        cube = _cube(r, grid, centre.device)
        step = max(1, pairs_per_chunk // cube.shape[0])
        for start in range(0, members.numel(), step):
            rows = members[start:start + step]
            c = centre[rows]
            valid = torch.ones(rows.numel(), cube.shape[0], dtype=torch.bool, device=centre.device)
            for axis, n in enumerate(grid):  # per axis: (n, O) comparisons instead of an (n, O, 3) tensor
                v = c[:, axis, None] + cube[None, :, axis]
                valid &= (v >= 0) & (v < n)
            flat = (flat_index(c, grid)[:, None] + flat_index(cube, grid)[None]).masked_fill(~valid, 0)
            yield rows, cube.to(torch.float32) * voxel_size, flat, valid


def _factors(means: Tensor, cov_inv: Tensor, centre: Tensor, pc_min: Tensor,
             voxel_size: float) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The per-Gaussian factors of the pairs' Mahalanobis form: (d0ᵀ A d0 (n,), A d0 (n, 3), A's (xx, yy, zz,
    xy, yz, xz) entries (n, 6)), with A = Σ⁻¹ (n, 3, 3) and d0 (n, 3) metres = the centre of the mean's voxel
    minus the mean. Differentiable in means and cov_inv."""
    d0 = pc_min + (centre.to(means.dtype) + 0.5) * voxel_size - means  # (n, 3)
    a_d0 = (cov_inv @ d0[:, :, None]).squeeze(-1)
    a6 = torch.stack([cov_inv[:, 0, 0], cov_inv[:, 1, 1], cov_inv[:, 2, 2], cov_inv[:, 0, 1], cov_inv[:, 1, 2],
                      cov_inv[:, 0, 2]], 1)  # fmt: skip
    return (d0 * a_d0).sum(-1), a_d0, a6


def _quadratic(offsets: Tensor) -> Tensor:
    """(O, 3) metres -> (6, O): the monomials o² and 2 o o' matching the factors' six entries of A."""
    o = offsets
    return torch.stack([o[:, 0] ** 2, o[:, 1] ** 2, o[:, 2] ** 2, 2 * o[:, 0] * o[:, 1], 2 * o[:, 1] * o[:, 2],
                        2 * o[:, 0] * o[:, 2]])  # fmt: skip


def _falloff(factors: tuple[Tensor, Tensor, Tensor], offsets: Tensor, valid: Tensor) -> Tensor:
    """(n, O) exp(-½ dᵀ Σ⁻¹ d) of every pair of a chunk, 0 outside the grid; offsets (O, 3) metres.

    The voxel centre of a pair is the centre of the mean's voxel plus a cube offset o, so
    dᵀ A d = d0ᵀ A d0 + 2 (A d0)·o + oᵀ A o: two small matrix products over the cube instead of an (n, O, 3)
    difference tensor; maha is linear in the three factors, which `_Splat.backward` uses.
    """
    quad_d0, a_d0, a6 = factors
    maha = quad_d0[:, None] + 2 * a_d0 @ offsets.T + a6 @ _quadratic(offsets)
    return torch.exp(-0.5 * maha) * valid


class _Splat(torch.autograd.Function):
    """The pair sum with bounded memory: forward adds each chunk's (n x O, C) contributions into one (V, C)
    accumulator in place and keeps nothing per pair; backward regenerates each chunk's (n, O) weights w (computed
    twice, as with activation checkpointing) and differentiates them by hand, with g = grad_out at the pairs'
    voxels (n, O, C):
        grad_sem = Σ_o w g,   grad_w = g · sem          (batched matrix products)
        grad_op = Σ_o grad_w e   (w = op e),   grad_maha = -½ grad_w w,
    and grad_maha reaches the means and Σ⁻¹ through the (n, ...) factors of `_factors` (maha is linear in them,
    with coefficients 1, 2 o and the quadratic monomials of o): only those small tensors go through autograd."""

    @staticmethod
    @full_precision
    def forward(ctx, means, cov_inv, opacities, semantics, lead, centre, radius, pc_min, voxel_size, grid,
                pairs_per_chunk):  # fmt: skip
        # The lead channel (V,) is written as column 0 and the Gaussians' semantics padded with a zero column in
        # front: the output is the (V, 1 + C) logits themselves, no concatenation (and its backward) after.
        out = lead.new_zeros(lead.shape[0], 1 + semantics.shape[-1])
        out[:, 0] = lead
        padded = torch.cat([semantics.new_zeros(semantics.shape[0], 1), semantics], 1)
        for rows, offsets, flat, valid in _chunks(centre, radius, grid, voxel_size, pairs_per_chunk):
            offsets = offsets.to(means.dtype)
            e = _falloff(_factors(means[rows], cov_inv[rows], centre[rows], pc_min, voxel_size), offsets, valid)
            weight = opacities[rows][:, None] * e
            out.index_add_(0, flat.flatten(), (weight[..., None] * padded[rows][:, None]).flatten(0, 1))
        ctx.save_for_backward(means, cov_inv, opacities, padded, centre, radius, pc_min)
        ctx.settings = (voxel_size, grid, pairs_per_chunk)
        return out

    @staticmethod
    @full_precision  # the recomputation runs in the forward's precision, whatever autocast says at backward
    def backward(ctx, grad_out):
        means, cov_inv, opacities, padded, centre, radius, pc_min = ctx.saved_tensors
        voxel_size, grid, pairs_per_chunk = ctx.settings
        wanted = ctx.needs_input_grad[:4]
        grads = [torch.zeros_like(t) if w else None for t, w in zip((means, cov_inv, opacities, padded), wanted)]
        grad_lead = grad_out[:, 0] if ctx.needs_input_grad[4] else None
        if not any(wanted):
            return (*grads, grad_lead, None, None, None, None, None, None)
        grad_out = grad_out.contiguous()
        for rows, offsets, flat, valid in _chunks(centre, radius, grid, voxel_size, pairs_per_chunk):
            offsets = offsets.to(means.dtype)
            with torch.enable_grad():
                local = [t[rows].detach().requires_grad_(w) for t, w in zip((means, cov_inv), wanted[:2])]
                factors = _factors(*local, centre[rows], pc_min, voxel_size)
            e = _falloff([f.detach() for f in factors], offsets, valid)
            weight = opacities[rows][:, None] * e
            g = grad_out.index_select(0, flat.flatten()).view(*flat.shape, -1)  # (n, O, 1 + C)
            if wanted[3]:
                grads[3].index_add_(0, rows, torch.bmm(weight[:, None], g).squeeze(1))
            if not any(wanted[:3]):
                continue
            grad_w = torch.bmm(g, padded[rows][:, :, None]).squeeze(-1)  # (n, O); the zero column adds 0
            if wanted[2]:
                grads[2].index_add_(0, rows, (grad_w * e).sum(1))
            if any(wanted[:2]):
                grad_maha = -0.5 * grad_w * weight
                seeds = (grad_maha.sum(1), 2 * grad_maha @ offsets, grad_maha @ _quadratic(offsets).T)
                used = [(f, s) for f, s in zip(factors, seeds) if f.requires_grad]  # A6 is free of the means
                found = iter(torch.autograd.grad([f for f, _ in used], [t for t in local if t.requires_grad],
                                                 [s for _, s in used]))  # fmt: skip
                for i in (0, 1):
                    if wanted[i]:
                        grads[i].index_add_(0, rows, next(found))
        if wanted[3]:
            grads[3] = grads[3][:, 1:]
        return (*grads, grad_lead, None, None, None, None, None, None)


@full_precision
def splat_semantics(means: Tensor, scales: Tensor, quats: Tensor, opacities: Tensor, semantics: Tensor,
                    pc_min: Sequence[float] = POINT_CLOUD_RANGE[:3], voxel_size: float = VOXEL_SIZE,
                    grid: Sequence[int] = GRID, pairs_per_chunk: int = PAIRS_PER_CHUNK,
                    lead: Tensor | None = None) -> Tensor:  # fmt: skip
    """Σ_g opacity_g exp(-½ dᵀ Σ_g⁻¹ d) sem_g at every voxel centre, each Gaussian over its 3σ voxel cube.

    means (G, 3) metres; scales (G, 3) metres; quats (G, 4) unit w, x, y, z; opacities (G,); semantics (G, C).
    pc_min: the grid's lower corner (metres); voxel_size: metres; grid: (X, Y, Z) voxels.
    Returns (X * Y * Z, C), voxels in x-major order (index (x * Y + y) * Z + z, as `occupancy.reshape(-1)`);
    with `lead` (X * Y * Z,) given, (X * Y * Z, 1 + C) with `lead` as column 0 (the head's empty channel, written
    in place instead of concatenated after: the loss reads these logits as they are).
    Differentiable in means, scales, quats, opacities, semantics and lead (not twice). Runs in float32 (float64
    inputs: float64) whatever the autocast state (sqs/model/precision.py); returns that dtype.
    """
    grid = tuple(int(n) for n in grid)
    lo = means.new_tensor(pc_min)
    cov_inv = inverse_covariance(scales, quats)
    radius = voxel_radius(scales, voxel_size)
    centre = torch.floor((means.detach() - lo) / voxel_size).long()
    centre = torch.minimum(centre.clamp_min(0), torch.tensor(grid, device=means.device) - 1)
    first = means.new_zeros(math.prod(grid)) if lead is None else lead
    out = _Splat.apply(means, cov_inv, opacities, semantics, first, centre, radius, lo, voxel_size, grid,
                       pairs_per_chunk)  # fmt: skip
    return out[:, 1:] if lead is None else out


def empty_falloff(pc_min: Sequence[float], voxel_size: float, grid: Sequence[int]) -> Tensor:
    """(X * Y * Z,) float32 exp(-½ dᵀ Σ⁻¹ d) of the empty Gaussian (EMPTY_MEAN, EMPTY_SCALE, no rotation) at
    every voxel centre, x-major; pc_min metres, voxel_size metres, grid (X, Y, Z) voxels."""
    axes = [lo + voxel_size * (torch.arange(n, dtype=torch.float32) + 0.5) for lo, n in zip(pc_min, grid)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    z = (centres - torch.tensor(EMPTY_MEAN)) / torch.tensor(EMPTY_SCALE)
    return torch.exp(-0.5 * z.square().sum(-1))


class GaussianToVoxel(nn.Module):
    """Gaussians with semantics -> voxel logits (B, X, Y, Z, 1 + S) with the empty Gaussian on channel 0, or
    (B, X, Y, Z, S) without it (see the module docstring).

    Args:
        pc_min, voxel_size, grid: the occupancy grid (SurroundOcc: (-50, -50, -5) m, 0.5 m, 200 x 200 x 16).
        empty_scalar_init: the learnable empty Gaussian's initial weight (GaussianFormer: 10).
        pairs_per_chunk: (Gaussian, voxel) pairs per chunk, the memory bound (about 4 x (C + 16) bytes a pair).
        empty_gaussian: add the empty Gaussian (GaussianFormer's `with_empty`); without it the head has no
            parameters.

    forward(gaussians: Gaussians with means (B, G, 3), scales, quats, opacities (B, G), semantics (B, G, S))
        -> logits (B, X, Y, Z, 1 + S), or (B, X, Y, Z, S) without the empty Gaussian.
    """

    def __init__(self, pc_min: Sequence[float] = POINT_CLOUD_RANGE[:3], voxel_size: float = VOXEL_SIZE,
                 grid: Sequence[int] = GRID, empty_scalar_init: float = EMPTY_SCALAR_INIT,
                 pairs_per_chunk: int = PAIRS_PER_CHUNK, empty_gaussian: bool = True):  # fmt: skip
        super().__init__()
        self.pc_min, self.voxel_size, self.grid = tuple(pc_min), voxel_size, tuple(int(n) for n in grid)
        self.pairs_per_chunk = pairs_per_chunk
        self.empty_gaussian = empty_gaussian
        if empty_gaussian:
            self.empty_scalar = nn.Parameter(torch.tensor(float(empty_scalar_init)))
            # The empty Gaussian never moves: its falloff at every voxel centre is a constant (V,) buffer.
            self.register_buffer("empty_weight", empty_falloff(self.pc_min, voxel_size, self.grid), persistent=False)

    def forward(self, gaussians: Gaussians) -> Tensor:
        if gaussians.semantics is None:
            raise ValueError("GaussianToVoxel: the Gaussians have no semantics (AnchorLayout.num_semantics = 0)")
        logits = []
        dtype = full_precision_dtype(gaussians.means)
        empty = self.empty_scalar.to(dtype) * self.empty_weight.to(dtype) if self.empty_gaussian else None
        for b in range(gaussians.means.shape[0]):
            logits.append(splat_semantics(gaussians.means[b], gaussians.scales[b], gaussians.quats[b],
                                          gaussians.opacities[b], gaussians.semantics[b], self.pc_min,
                                          self.voxel_size, self.grid, self.pairs_per_chunk, empty))  # fmt: skip
        # One sample (the usual batch) needs no stacking copy.
        out = logits[0][None] if len(logits) == 1 else torch.stack(logits)
        return out.unflatten(1, self.grid)

