"""Benchmark of the Gaussian splatting renderer on CPU: one JSON line per configuration.

    python bench/render.py                    # the default configurations (about 3 minutes on 2 cores)
    python bench/render.py --quick            # the 64x176 and small-scene rows only
    python bench/render.py --threads 1 --repeats 5

Scene: 25,600 Gaussians uniform in a nuScenes-like point-cloud range [-50, -50, -5, 50, 50, 3] m (as
GaussianFormer-style decoders start), scales 0.1-0.5 m per axis, random rotations, opacities 0.05-0.95,
RGB colours, seen by six ring cameras with nuScenes intrinsics resized to the image width and cropped at
the top (BEVDet-style). The "reference" scene is the one of shared/reference/renderer.md §4.4 (x, y in
[-40, 40], z in [-1, 5.4] m, scales 0.2-0.8 m), on which the earlier pure-torch design measured 5.3 s for
6 x 128 x 352 forward + backward.

Method. Each (configuration, backend) runs in a fresh subprocess with torch.set_num_threads(--threads).
Times are wall-clock medians over --repeats runs after one warm-up run (reported as cold_s, since the
first run also pays for page faults and allocator growth), with the fastest run as fwd_bwd_min_s and the
1-minute load average before the row as loadavg_1m: with 2 threads on 2 cores, any other busy process
stalls every parallel op, so rows measured under load are slower; fwd_bwd_cpu_s (process CPU time, median)
is what a 1-thread run would take on an idle core. fwd_s is the forward with inputs that require
grad (as in training), fwd_bwd_s the forward plus backward of loss = mean(rgb²) + 0.01 mean(depth) +
mean(alpha). Peak memory: peak_rss_mb is resource.getrusage(RUSAGE_SELF).ru_maxrss after the cold run
minus ru_maxrss before it, i.e. the growth of the process's resident high-water mark over its first
forward + backward (tracemalloc cannot see torch's allocations). The dense renderer (every Gaussian at
every pixel, plain autograd) is the baseline; it runs where its estimated memory fits --dense-budget-gb,
in the same invocation, and speedup_vs_dense = dense fwd_bwd_s / torch fwd_bwd_s.
"""

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import torch

# nuScenes-like rig: name, yaw (degrees, 0 = forward along +x, counter-clockwise), focal length at 1600 px.
RING = [("FRONT", 0.0, 1266.0), ("FRONT_RIGHT", -55.0, 1260.0), ("FRONT_LEFT", 55.0, 1257.0),
        ("BACK", 180.0, 809.0), ("BACK_LEFT", 110.0, 1256.0), ("BACK_RIGHT", -110.0, 1259.0)]  # fmt: skip
SCENES = {
    # name: (point-cloud range x0, y0, z0, x1, y1, z1 in metres, scale range in metres)
    "driving": ((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.1, 0.5)),
    "reference": ((-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), (0.2, 0.8)),
}
REFERENCE_DESIGN_FWD_BWD_S = {(25_600, 64, 176): 1.37, (25_600, 128, 352): 5.34, (25_600, 256, 704): 20.33}

DEFAULT_CONFIGS = [
    # (scene, gaussians, height, width)
    ("driving", 2_000, 32, 88),  # small enough for the dense baseline
    ("driving", 2_000, 64, 176),
    ("driving", 25_600, 64, 176),
    ("driving", 25_600, 128, 352),
    ("driving", 25_600, 256, 704),
    ("reference", 25_600, 128, 352),
]
QUICK_CONFIGS = DEFAULT_CONFIGS[:3]
DENSE_BYTES_PER_PAIR = 80  # measured order of the dense renderer's autograd state, float32


def ring_cameras(width: int, height: int, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(6, 4, 4) world -> camera viewmats and (6, 3, 3) intrinsics for a (width, height) image.

    The 1600 x 900 nuScenes image is resized by width / 1600 and cropped at the top to `height` rows, so the
    horizon sits in the upper part of the image; cameras 1.5 m above the ground (z = -0.3 in a LiDAR frame
    1.8 m up), 0.8 m from the rig centre, looking level. World frame: x forward, y left, z up.
    """
    scale = width / 1600.0
    crop_top = 900.0 * scale - height
    views, Ks = [], []
    for _, yaw_deg, focal in RING:
        yaw = math.radians(yaw_deg)
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=torch.float64)
        down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        rot = torch.stack([right, down, fwd])  # rows: the camera axes in the world frame
        centre = 0.8 * fwd + torch.tensor([0.0, 0.0, -0.3], dtype=torch.float64)
        view = torch.eye(4, dtype=torch.float64)
        view[:3, :3], view[:3, 3] = rot, -rot @ centre
        views.append(view)
        f = focal * scale
        Ks.append(torch.tensor([[f, 0.0, 800.0 * scale], [0.0, f, 450.0 * scale - crop_top], [0.0, 0.0, 1.0]]))
    return torch.stack(views).to(dtype), torch.stack(Ks).to(dtype)


def make_scene(name: str = "driving", num_gaussians: int = 25_600, seed: int = 0, dtype=torch.float32) -> dict:
    """Gaussians uniform in the scene's range: means, quats, scales, opacities (0.05-0.95), RGB colors."""
    pc_range, (s0, s1) = SCENES[name]
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    scene = dict(
        means=lo + (hi - lo) * torch.rand(num_gaussians, 3, generator=gen),
        quats=torch.randn(num_gaussians, 4, generator=gen),
        scales=s0 + (s1 - s0) * torch.rand(num_gaussians, 3, generator=gen),
        opacities=0.05 + 0.9 * torch.rand(num_gaussians, generator=gen),
        colors=torch.rand(num_gaussians, 3, generator=gen),
    )
    return {k: v.to(dtype) for k, v in scene.items()}


def loss_of(out) -> torch.Tensor:
    return out.rgb.square().mean() + 0.01 * out.depth.mean() + out.alpha.mean()


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def run_one(cfg: dict) -> dict:
    """Measure one (configuration, backend) in this process; returns the measurements."""
    from sqs.model.splat import render  # noqa: PLC0415
    from sqs.model.splat.project import project  # noqa: PLC0415
    from sqs.model.splat.tiles import bin_gaussians  # noqa: PLC0415
    from sqs.model.splat.torch_backend import DEPTH_BATCH, TILE_SIZE  # noqa: PLC0415

    torch.set_num_threads(cfg["threads"])
    width, height = cfg["width"], cfg["height"]
    scene = make_scene(cfg["scene"], cfg["gaussians"])
    viewmats, Ks = ring_cameras(width, height)
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

    def forward():
        return render(**params, viewmats=viewmats, Ks=Ks, width=width, height=height, backend=cfg["backend"])

    def step():
        for p in params.values():
            p.grad = None
        out = forward()
        loss_of(out).backward()
        return out

    before = _maxrss_mb()
    t0 = time.perf_counter()
    out = step()
    cold = time.perf_counter() - t0
    peak = _maxrss_mb() - before
    fwd, fwd_bwd, fwd_bwd_cpu = [], [], []
    for _ in range(cfg["repeats"]):
        t0 = time.perf_counter()
        forward()
        fwd.append(time.perf_counter() - t0)
    for _ in range(cfg["repeats"]):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        fwd_bwd.append(time.perf_counter() - t0)
        fwd_bwd_cpu.append(time.process_time() - c0)

    with torch.no_grad():  # workload statistics, not timed
        proj = project(*(scene[k][None] for k in ("means", "quats", "scales", "opacities")), viewmats[None],
                       Ks[None], width, height)  # fmt: skip
        vis = proj.visible.reshape(-1)
        idx = torch.nonzero(vis).squeeze(1)
        bins = bin_gaussians(proj.means2d.reshape(-1, 2)[idx], proj.conics.reshape(-1, 3)[idx],
                             scene["opacities"].repeat(6)[idx], proj.radii.reshape(-1, 2)[idx],
                             proj.depths.reshape(-1)[idx], idx // cfg["gaussians"], 6, width, height,
                             TILE_SIZE, DEPTH_BATCH)  # fmt: skip
    if cfg.get("save"):
        torch.save({k: getattr(out, k).detach() for k in ("rgb", "depth", "alpha")}, cfg["save"])
    return dict(
        fwd_s=statistics.median(fwd), fwd_bwd_s=statistics.median(fwd_bwd), fwd_bwd_min_s=min(fwd_bwd),
        fwd_bwd_cpu_s=statistics.median(fwd_bwd_cpu),
        cold_s=cold, peak_rss_mb=peak,
        visible=int(vis.sum()), intersections=int((bins.slots >= 0).sum()), alpha_mean=out.alpha.mean().item(),
        tile_size=TILE_SIZE, depth_batch=DEPTH_BATCH,
    )  # fmt: skip


def in_subprocess(cfg: dict) -> dict:
    """run_one in a fresh interpreter, so that its peak memory is its own."""
    env = {**os.environ, "OMP_NUM_THREADS": str(cfg["threads"])}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--one", json.dumps(cfg)],
                          capture_output=True, text=True, env=env, check=False)  # fmt: skip
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def dense_estimate_gb(result: dict, height: int, width: int) -> float:
    """Dense pairs = every visible (camera, Gaussian) entry at every pixel of its camera."""
    return result["visible"] * height * width * DENSE_BYTES_PER_PAIR / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="only the small rows")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dense-budget-gb", type=float, default=3.0, help="run the dense baseline below this")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(json.loads(args.one))))
        return

    for scene, gaussians, height, width in QUICK_CONFIGS if args.quick else DEFAULT_CONFIGS:
        base = dict(scene=scene, gaussians=gaussians, cameras=6, height=height, width=width,
                    threads=args.threads, repeats=args.repeats)  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            torch_out, dense_out = os.path.join(tmp, "torch.pt"), os.path.join(tmp, "dense.pt")
            row = {"bench": "render", **base, "backend": "torch"}
            row["loadavg_1m"] = os.getloadavg()[0]  # other processes on these cores make timings noisy
            res = in_subprocess({**base, "backend": "torch", "save": torch_out})
            row.update(res)
            quoted = REFERENCE_DESIGN_FWD_BWD_S.get((gaussians, height, width))
            if scene == "reference" and quoted:
                row["reference_design_fwd_bwd_s"] = quoted  # quoted from renderer.md §4.5, not measured here
            if "error" not in res:
                estimate = dense_estimate_gb(res, height, width)
                if estimate <= args.dense_budget_gb:
                    dense = in_subprocess({**base, "backend": "dense", "save": dense_out})
                    row.update({f"dense_{k}": v for k, v in dense.items() if k in ("fwd_s", "fwd_bwd_s", "peak_rss_mb",
                                                                                  "error")})  # fmt: skip
                    if "error" not in dense:
                        row["speedup_vs_dense"] = dense["fwd_bwd_s"] / res["fwd_bwd_s"]
                        a, b = torch.load(torch_out), torch.load(dense_out)
                        row["max_abs_diff_vs_dense"] = {k: (a[k] - b[k]).abs().max().item() for k in a}
                else:
                    row["dense_skipped"] = f"estimated {estimate:.0f} GB > --dense-budget-gb {args.dense_budget_gb}"
        print(json.dumps(_rounded(row)), flush=True)


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    return float(f"{x:.4g}") if isinstance(x, float) else x


if __name__ == "__main__":
    main()
