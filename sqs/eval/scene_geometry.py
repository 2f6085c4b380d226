"""What a pre-trained network's Gaussians know of the scene, and the floors that say whether it is anything.

A render that matches the images proves little on its own: a network can memorise one depth map per pixel, or
place its Gaussians the same way whatever the images show, and still lower its loss. These measures tell a learnt
scene from a learnt average (the pre-training evaluation, sqs/infer/evaluate_pretrain.py, reports them side by
side):

Image-blind floors (the numbers a network that ignores its images can reach):
- `best_constant_depth`: the median of every training depth (the L1-optimal constant);
- `per_pixel_median_depth`: per camera and pixel, the median over the training samples with a return there;
- a network's own mean render over the evaluated samples (`mean_over_samples`): what its depth would be if it
  rendered the same picture for every sample;
- `best_constant_colour`: the mean training colour per channel (the MSE-, so PSNR-optimal constant).

Geometry of the Gaussians:
- `position_spread`: per Gaussian, the RMS distance of its mean from its average position over the samples; the
  median over Gaussians. Near zero: the Gaussians sit where they sit whatever the images show.
- `surface_share`: the opacity-weighted share of Gaussians within `reach` voxels of a surface grid (`surface_grid`:
  the occupancy labels, or the LiDAR returns voxelised where there are none). Measured against the sample's own
  scene and against another scene's, the difference is what the network read from the images.
- `probe_auc`: a linear probe (logistic regression) of "is this Gaussian on a surface" from features, scored
  by its ROC AUC on held-out samples; with positions only it measures what the average layout gives away.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from sqs.data.surroundocc import POINT_CLOUD_RANGE as GRID_RANGE  # where surface grids lie, whatever the model's range

VOXEL = 0.5  # metres: the occupancy grid's voxel (SurroundOcc's, sqs/data/surroundocc.py)


# -- image-blind floors ------------------------------------------------------------------------------------------


def depth_errors(pred: Tensor, target: Tensor) -> dict[str, float]:
    """L1 (metres) and AbsRel of pred against target over pixels with target > 0; pred and target of one shape."""
    mask = target > 0
    if not bool(mask.any()):
        return {"l1": float("nan"), "abs_rel": float("nan")}
    diff = (pred[mask] - target[mask]).abs()
    return {"l1": float(diff.mean()), "abs_rel": float((diff / target[mask]).mean())}


def coverage(depth: Tensor, alpha: Tensor, target: Tensor) -> dict[str, float]:
    """How opaque the render is where the LiDAR sees a surface, and how far what it shows lies there.

    depth: the accumulated depth Σ z α T; alpha: the accumulated opacity; target: LiDAR depth (0 = no return); one
    shape. Returns the median alpha over the pixels with a return and the median of (depth / alpha) / target
    there: the depth of what the pixel shows over the surface's (1 when the Gaussians sit on the surfaces; an
    accumulated depth that matches its target at alpha 0.5 puts them twice as far). NaN without returns."""
    mask = target > 0
    if not bool(mask.any()):
        return {"alpha_median": float("nan"), "shown_depth_ratio": float("nan")}
    a = alpha[mask]
    shown = depth[mask] / a.clamp_min(1e-3)
    return {"alpha_median": float(a.median()), "shown_depth_ratio": float((shown / target[mask]).median())}


def psnr_db(pred: Tensor, target: Tensor) -> float:
    """PSNR in dB of colours in [0, 1] (pred clamped first), over every element."""
    mse = (pred.clamp(0, 1) - target).square().mean()
    return float(-10.0 * torch.log10(mse.clamp_min(1e-10)))


def best_constant_depth(train_depth: Tensor) -> float:
    """The median of the training depths (S, N, h, w) with a return (metres)."""
    values = train_depth[train_depth > 0]
    if values.numel() == 0:
        raise ValueError("best_constant_depth: the training samples hold no LiDAR return")
    return float(values.median())


def per_pixel_median_depth(train_depth: Tensor) -> Tensor:
    """(S, N, h, w) training depths, 0 = none -> (N, h, w): per pixel, the median over the samples with a return
    there; pixels without any return take the median of all depths."""
    fallback = best_constant_depth(train_depth)
    masked = torch.where(train_depth > 0, train_depth, torch.full_like(train_depth, float("nan")))
    median = masked.nanmedian(dim=0).values
    return torch.where(torch.isnan(median), torch.full_like(median, fallback), median)


def mean_over_samples(values: Tensor) -> Tensor:
    """(S, ...) per-sample renders -> (...) their mean: the render of a network that ignores its images."""
    return values.mean(dim=0)


def best_constant_colour(train_rgb: Tensor) -> Tensor:
    """(S, N, h, w, 3) training colours in [0, 1] -> (3,) their mean per channel."""
    return train_rgb.reshape(-1, 3).mean(dim=0)


# -- where the Gaussians are -------------------------------------------------------------------------------------


def position_spread(means: Tensor) -> float:
    """(S, K, 3) means of the same K Gaussians in S samples (metres) -> the median over Gaussians of their RMS
    distance from their average position. S >= 2."""
    if means.shape[0] < 2:
        raise ValueError(f"position_spread: needs at least 2 samples, got {means.shape[0]}")
    deviation = means - means.mean(dim=0, keepdim=True)
    return float(deviation.square().sum(-1).mean(0).sqrt().median())


def grid_shape(pc_range: Sequence[float], voxel: float = VOXEL) -> tuple[int, int, int]:
    return tuple(int(round((pc_range[i + 3] - pc_range[i]) / voxel)) for i in range(3))


def voxel_index(points: Tensor, pc_range: Sequence[float], voxel: float = VOXEL) -> tuple[Tensor, Tensor]:
    """(P, 3) metres -> ((P, 3) int64 voxel indices, (P,) bool inside the grid)."""
    lo = points.new_tensor(pc_range[:3])
    index = torch.floor((points - lo) / voxel).long()
    inside = ((index >= 0) & (index < index.new_tensor(grid_shape(pc_range, voxel)))).all(-1)
    return index, inside


def surface_grid(occupancy: Tensor | None, depth: Tensor, intrinsics: Tensor, cam2lidar: Tensor,
                 grid_range: Sequence[float] = GRID_RANGE, voxel: float = VOXEL) -> Tensor:  # fmt: skip
    """A sample's surfaces as a (X, Y, Z) bool grid over grid_range (SurroundOcc's grid): its occupancy labels
    where it has them (0 empty, 255 noise, both not a surface), else its LiDAR returns voxelised.

    occupancy: (X, Y, Z) uint8 or None; depth (N, H, W) camera z in metres (0 = no return); intrinsics (N, 3, 3)
    pixels of H x W; cam2lidar (N, 4, 4).
    """
    if occupancy is not None:
        return (occupancy != 0) & (occupancy != 255)
    grid = torch.zeros(grid_shape(grid_range, voxel), dtype=torch.bool)
    points = unproject_depth(depth, intrinsics, cam2lidar)
    index, inside = voxel_index(points, grid_range, voxel)
    index = index[inside]
    grid[index[:, 0], index[:, 1], index[:, 2]] = True
    return grid


def unproject_depth(depth: Tensor, intrinsics: Tensor, cam2lidar: Tensor) -> Tensor:
    """(N, H, W) camera z (metres, 0 = none), (N, 3, 3), (N, 4, 4) -> (P, 3) LiDAR-frame points of the returns,
    each at its pixel's centre."""
    cams, rows, cols = torch.nonzero(depth > 0, as_tuple=True)
    z = depth[cams, rows, cols].double()
    k = intrinsics[cams].double()
    x = (cols.double() + 0.5 - k[:, 0, 2]) / k[:, 0, 0] * z
    y = (rows.double() + 0.5 - k[:, 1, 2]) / k[:, 1, 1] * z
    camera = torch.stack([x, y, z, torch.ones_like(z)], -1)
    return torch.einsum("pij,pj->pi", cam2lidar[cams].double(), camera)[:, :3].float()


def near_surface(means: Tensor, grid: Tensor, grid_range: Sequence[float] = GRID_RANGE, reach: int = 1,
                 voxel: float = VOXEL) -> Tensor:  # fmt: skip
    """(K, 3) metres -> (K,) bool: the voxel holding the mean is within `reach` voxels (Chebyshev) of a surface
    voxel of `grid` (X, Y, Z) bool over grid_range; means outside the grid are not."""
    dilated = F.max_pool3d(grid[None, None].float(), 2 * reach + 1, stride=1, padding=reach)[0, 0] > 0
    index, inside = voxel_index(means, grid_range, voxel)
    index = index.clamp_min(0).minimum(index.new_tensor(grid.shape) - 1)
    return dilated[index[:, 0], index[:, 1], index[:, 2]] & inside


def surface_share(means: Tensor, opacities: Tensor, grid: Tensor, grid_range: Sequence[float] = GRID_RANGE,
                  reach: int = 1, voxel: float = VOXEL) -> float:  # fmt: skip
    """The opacity-weighted share of (K, 3) means with (K,) opacities that lie near the surfaces of `grid`."""
    near = near_surface(means, grid, grid_range, reach, voxel).to(opacities.dtype)
    return float((near * opacities).sum() / opacities.sum().clamp_min(1e-12))


# -- a linear probe ----------------------------------------------------------------------------------------------


def roc_auc(scores: Tensor, labels: Tensor) -> float:
    """The ROC AUC of (P,) scores for (P,) bool labels: the probability that a positive outscores a negative
    (ties count half). NaN when one class is absent."""
    labels = labels.bool()
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    order = torch.argsort(scores.double())
    ranks = torch.empty_like(order, dtype=torch.float64)
    ranks[order] = torch.arange(1, len(scores) + 1, dtype=torch.float64)
    # Tied scores share their mean rank.
    sorted_scores = scores.double()[order]
    _, inverse, counts = torch.unique_consecutive(sorted_scores, return_inverse=True, return_counts=True)
    ends = counts.cumsum(0).double()
    mean_rank = ends - (counts.double() - 1) / 2
    ranks[order] = mean_rank[inverse]
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


class Probe:
    """A linear probe: standardise (P, F) features with the training set's statistics, then logistic regression
    with an L2 penalty `weight_decay`, fitted by L-BFGS in float64 (a convex problem: the optimum, not a
    schedule, decides the result)."""

    def __init__(self, weight_decay: float = 1e-3, iterations: int = 100):
        self.weight_decay, self.iterations = weight_decay, iterations

    def fit(self, features: Tensor, labels: Tensor) -> "Probe":
        x = features.double()
        self.mean, self.scale = x.mean(0), x.std(0).clamp_min(1e-8)
        x = (x - self.mean) / self.scale
        y = labels.double()
        self.weight = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
        self.bias = torch.zeros((), dtype=torch.float64, requires_grad=True)
        optimiser = torch.optim.LBFGS([self.weight, self.bias], max_iter=self.iterations,
                                      line_search_fn="strong_wolfe")  # fmt: skip

        def closure():
            optimiser.zero_grad()
            loss = F.binary_cross_entropy_with_logits(x @ self.weight + self.bias, y)
            loss = loss + 0.5 * self.weight_decay * self.weight.square().sum()
            loss.backward()
            return loss

        optimiser.step(closure)
        return self

    def scores(self, features: Tensor) -> Tensor:
        with torch.no_grad():
            return ((features.double() - self.mean) / self.scale) @ self.weight + self.bias


def probe_auc(train_features: Tensor, train_labels: Tensor, val_features: Tensor, val_labels: Tensor,
              weight_decay: float = 1e-3) -> float:  # fmt: skip
    """Fit a Probe on the training (P, F) features and (P,) labels; its ROC AUC on the validation ones."""
    probe = Probe(weight_decay).fit(train_features, train_labels)
    return roc_auc(probe.scores(val_features), val_labels)


def position_features(means: Tensor, pc_range: Sequence[float]) -> Tensor:
    """(P, 3) metres -> (P, 9): the position normalised to the range, its squares and its pairwise products, so
    a linear probe can draw a curved layout (a ground layer, a street) from positions alone."""
    lo, hi = means.new_tensor(pc_range[:3]), means.new_tensor(pc_range[3:])
    u = 2 * (means - lo) / (hi - lo) - 1
    pairs = torch.stack([u[:, 0] * u[:, 1], u[:, 0] * u[:, 2], u[:, 1] * u[:, 2]], -1)
    return torch.cat([u, u.square(), pairs], -1)
