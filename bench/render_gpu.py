"""The torch backend against gsplat on one CUDA GPU: output parity and step times, one JSON line per size.

    pip install 'sqs[cuda]'         # gsplat; its CUDA code is built on first use (needs nvcc) or prebuilt
    python bench/render_gpu.py      # 25,600 Gaussians x 6 cameras at 128x352 and 256x704, ~1 minute

Both backends get the same float32 CUDA inputs (bench/render.py's driving scene). Parity: mean and max
absolute differences of rgb, alpha and depth (depth also relative to the mean depth); they pass at
<= 1e-4 on average (gsplat composites with --use_fast_math exponentials and may stop a pixel one Gaussian
earlier or later, so single pixels may differ more). Gradients: the cosine similarity of each input's
gradient between the backends. Times: CUDA-synchronised medians after warm-up of the forward (inputs
requiring grad) and forward + backward; peak memory is torch.cuda.max_memory_allocated over one step.
ratio = torch time / gsplat time. Exit status 1 when parity fails or the GPU or gsplat is missing.
The asserted parity check (every gradient, SH degree 3, a background, near/far 0.1 / 64 m, a batch) is
tests/test_gpu.py (`pytest -m gpu`); this script measures speed.
"""

import argparse
import importlib.util
import json
import os
import statistics
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the repository root, for `sqs`

from sqs.model.splat import render  # noqa: E402

NAMES = ("means", "quats", "scales", "opacities", "colors")


def _bench_module():
    """bench/render.py, for its scene (loaded by path: `render` would clash with the function)."""
    spec = importlib.util.spec_from_file_location("bench_render", os.path.join(HERE, "render.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def compare(bench, gaussians: int, height: int, width: int, repeats: int) -> dict:
    scene = {k: v.cuda() for k, v in bench.make_scene("driving", gaussians).items()}
    viewmats, Ks = (x.cuda() for x in bench.ring_cameras(width, height))
    row = {"bench": "render_gpu", "device": torch.cuda.get_device_name(), "gaussians": gaussians, "cameras": 6,
           "height": height, "width": width}  # fmt: skip
    outs, grads = {}, {}
    for backend in ("torch", "gsplat"):
        params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

        def forward():
            return render(**params, viewmats=viewmats, Ks=Ks, width=width, height=height, backend=backend)

        def step():
            for p in params.values():
                p.grad = None
            bench.loss_of(forward()).backward()

        for _ in range(2):  # warm-up: gsplat's first call may build its CUDA code; allocator growth
            step()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        step()
        row[f"{backend}_peak_mb"] = (torch.cuda.max_memory_allocated() - base) / 2**20
        grads[backend] = {k: params[k].grad.clone() for k in NAMES}
        with torch.no_grad():
            outs[backend] = forward()
        row[f"{backend}_fwd_s"] = _timed(forward, repeats)
        row[f"{backend}_fwd_bwd_s"] = _timed(step, repeats)

    a, b = outs["torch"], outs["gsplat"]
    for k in ("rgb", "alpha", "depth"):
        diff = (getattr(a, k) - getattr(b, k)).abs()
        row[f"{k}_mean_abs"], row[f"{k}_max_abs"] = diff.mean().item(), diff.max().item()
    row["depth_mean_rel"] = row["depth_mean_abs"] / b.depth.abs().mean().clamp_min(1e-12).item()
    for k in NAMES:
        row[f"grad_cos_{k}"] = torch.nn.functional.cosine_similarity(
            grads["torch"][k].flatten(), grads["gsplat"][k].flatten(), dim=0
        ).item()
    row["fwd_ratio"] = row["torch_fwd_s"] / row["gsplat_fwd_s"]
    row["fwd_bwd_ratio"] = row["torch_fwd_bwd_s"] / row["gsplat_fwd_bwd_s"]
    row["parity_ok"] = max(row["rgb_mean_abs"], row["alpha_mean_abs"], row["depth_mean_rel"]) <= 1e-4
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="128x352,256x704", help="HxW list")
    ap.add_argument("--gaussians", type=int, default=25_600)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print(json.dumps({"bench": "render_gpu", "error": "no CUDA device"}))
        return 1
    try:
        import gsplat  # noqa: PLC0415
    except ImportError as exc:
        print(json.dumps({"bench": "render_gpu", "error": f"gsplat not importable: {exc}"}))
        return 1
    bench = _bench_module()
    ok = True
    for size in args.sizes.split(","):
        height, width = (int(v) for v in size.lower().split("x"))
        row = compare(bench, args.gaussians, height, width, args.repeats)
        row["gsplat_version"] = getattr(gsplat, "__version__", "?")
        ok &= row["parity_ok"]
        print(json.dumps({k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
