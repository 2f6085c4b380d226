"""Benchmark of the occupancy head's Gaussian-to-voxel splatting and the query interaction's neighbour search,
each beside a naive baseline measured in the same run; one JSON line per measurement.

    python bench/occupancy.py                 # paper scale: 25,600 Gaussians, 200 x 200 x 16 voxels, 25,600 queries
    python bench/occupancy.py --threads 2 --repeats 3 --gaussians 25600

Scene: Gaussians (and task queries) as a decoder sees them mid-training: half uniform over SurroundOcc's range
[-50, -50, -5, 50, 50, 3] m, half on a ground layer (z = -1.5 ± 0.3 m), scales 0.08-0.64 m (GaussianFormer's
range), random rotations, opacities in (0, 1), 16 class scores.

Splatting rows: "ours" is sqs.model.gaussian_to_voxel.splat_semantics (no grad, and forward + backward of a random
linear loss); "per_gaussian_loop" is the direct reading of GaussianFormer's rule, one Python iteration per
Gaussian over its own voxel box, the same sums (max abs difference reported); "dense_all_pairs" evaluates every
Gaussian at every voxel (no boxes). Both baselines run on a slice of the Gaussians and are scaled linearly to
all of them (`extrapolated_from`: their cost is linear in the Gaussians), since at 25,600 they take minutes.
Neighbour rows (k = 16): "ours" is sqs.model.interaction.knn; "dense_cdist_topk" builds the full Q x G float32
distance matrix (2.6 GB at 25,600²) and takes a top-k; "chunked_dense" is the same in blocks of 1,024 queries
(bounded memory, no spatial pruning). Every row reports the median and minimum wall time over --repeats runs
after a warm-up, the 1-minute load average before it, and the growth of the process's peak RSS.
"""

import argparse
import json
import math
import os
import resource
import statistics
import time

import torch

from sqs.data.surroundocc import GRID, POINT_CLOUD_RANGE, VOXEL_SIZE
from sqs.model.gaussian_to_voxel import inverse_covariance, splat_semantics, voxel_radius
from sqs.model.interaction import knn


def scene(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(POINT_CLOUD_RANGE[:3]), torch.tensor(POINT_CLOUD_RANGE[3:])
    means = lo + torch.rand(n, 3, generator=g) * (hi - lo)
    ground = torch.arange(n) % 2 == 1
    means[ground, 2] = -1.5 + 0.3 * torch.randn(int(ground.sum()), generator=g)
    scales = 0.08 + torch.rand(n, 3, generator=g) * 0.56
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    return means, scales, quats, torch.rand(n, generator=g), torch.rand(n, 16, generator=g)


def per_gaussian_loop(means, scales, quats, opacities, semantics):
    """GaussianFormer's rule read directly: every Gaussian adds to the voxel centres of its own box."""
    lo = torch.tensor(POINT_CLOUD_RANGE[:3])
    out = torch.zeros(math.prod(GRID), semantics.shape[1])
    cov_inv = inverse_covariance(scales, quats)
    radius = voxel_radius(scales, VOXEL_SIZE).tolist()
    centre = torch.floor((means - lo) / VOXEL_SIZE).long()
    for g in range(means.shape[0]):
        axes = [torch.arange(max(0, int(centre[g, a]) - radius[g]), min(GRID[a], int(centre[g, a]) + radius[g] + 1))
                for a in range(3)]  # fmt: skip
        vox = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        d = lo + (vox + 0.5) * VOXEL_SIZE - means[g]
        w = opacities[g] * torch.exp(-0.5 * ((d @ cov_inv[g]) * d).sum(-1))
        out.index_add_(0, (vox[:, 0] * GRID[1] + vox[:, 1]) * GRID[2] + vox[:, 2], w[:, None] * semantics[g])
    return out


def dense_all_pairs(means, scales, quats, opacities, semantics, chunk: int = 16):
    """Every Gaussian at every voxel centre, `chunk` Gaussians at a time."""
    lo = torch.tensor(POINT_CLOUD_RANGE[:3])
    axes = [lo[a] + VOXEL_SIZE * (torch.arange(n) + 0.5) for a, n in enumerate(GRID)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    out = torch.zeros(centres.shape[0], semantics.shape[1])
    cov_inv = inverse_covariance(scales, quats)
    for s in range(0, means.shape[0], chunk):
        d = centres[None] - means[s:s + chunk, None]
        w = opacities[s:s + chunk, None] * torch.exp(-0.5 * torch.einsum("gpi,gij,gpj->gp", d, cov_inv[s:s + chunk], d))
        out += w.T @ semantics[s:s + chunk]
    return out


def dense_cdist_topk(q, p, k):
    return torch.cdist(q[0], p[0]).topk(k, largest=False)


def chunked_dense(q, p, k, chunk=1024):
    return [torch.cdist(q[0, s:s + chunk], p[0]).topk(k, largest=False) for s in range(0, q.shape[1], chunk)]


def measure(name, fn, repeats, warmup=True, **extra):
    """Run fn (once to warm up, then `repeats` times); print the row; return (fn's last result, row)."""
    load = os.getloadavg()[0]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    row = {"case": name, "median_s": round(statistics.median(times), 3), "min_s": round(min(times), 3),
           "loadavg_1m": round(load, 2), "peak_rss_growth_mb": round((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                                                      - rss0) / 1024, 1), **extra}  # fmt: skip
    print(json.dumps(row), flush=True)
    return result, row


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gaussians", type=int, default=25_600)
    ap.add_argument("--queries", type=int, default=25_600)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dense-slice", type=int, default=256, help="Gaussians the all-pairs baseline runs on")
    ap.add_argument("--loop-slice", type=int, default=2_000, help="Gaussians the per-Gaussian loop runs on")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    common = {"gaussians": args.gaussians, "grid": list(GRID), "threads": args.threads}

    gaussians = scene(args.gaussians)
    with torch.no_grad():
        measure("splat/ours/no_grad", lambda: splat_semantics(*gaussians), args.repeats, **common)
        part = [t[: args.loop_slice] for t in gaussians]
        loop, row = measure("splat/per_gaussian_loop", lambda: per_gaussian_loop(*part), 1, False, **common,
                            extrapolated_from=args.loop_slice)  # fmt: skip
        print(json.dumps({"case": "splat/per_gaussian_loop/extrapolated", **common,
                          "estimated_s": round(row["median_s"] * args.gaussians / args.loop_slice, 1)}), flush=True)
        print(json.dumps({"case": "splat/check", "gaussians": args.loop_slice,
                          "max_abs_diff_vs_loop": float((splat_semantics(*part) - loop).abs().max()),
                          "max_value": float(loop.abs().max())}), flush=True)  # fmt: skip
        part = [t[: args.dense_slice] for t in gaussians]
        _, row = measure("splat/dense_all_pairs", lambda: dense_all_pairs(*part), 1, False, **common,
                         extrapolated_from=args.dense_slice)  # fmt: skip
        print(json.dumps({"case": "splat/dense_all_pairs/extrapolated", **common,
                          "estimated_s": round(row["median_s"] * args.gaussians / args.dense_slice, 1)}), flush=True)
    grads = [t.clone().requires_grad_() for t in gaussians]
    weight = torch.randn(math.prod(GRID), 16)

    def fwd_bwd():
        (splat_semantics(*grads) * weight).sum().backward()

    measure("splat/ours/forward_backward", fwd_bwd, args.repeats, **common)

    q = scene(args.queries, seed=1)[0][None]
    p = gaussians[0][None]
    common = {"queries": args.queries, "gaussians": args.gaussians, "k": args.k, "threads": args.threads}
    (idx, dist, _), _ = measure("knn/ours", lambda: knn(q, p, args.k), args.repeats, **common)
    (ref_d, ref_i), _ = measure("knn/dense_cdist_topk", lambda: dense_cdist_topk(q, p, args.k), 1, False, **common)
    measure("knn/chunked_dense", lambda: chunked_dense(q, p, args.k), 1, False, **common)
    print(json.dumps({"case": "knn/check", "max_abs_dist_diff": float((dist[0].sort(-1).values - ref_d.sort(-1).values)
                                                                      .abs().max()),
                      "same_neighbours": float((idx[0].sort(-1).values == ref_i.sort(-1).values).float().mean())}),
          flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
