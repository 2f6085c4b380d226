"""Benchmark of the deformable convolution (DCNv2, sqs/model/deform_conv.py) and the paper's ResNet-101-DCN on
CPU: one JSON line per row.

    python bench/backbone.py                         # both parts (minutes on 2 cores)
    python bench/backbone.py --part dcn --repeats 7  # the layer only
    python bench/backbone.py --part resnet --camera-batch 1

Part "dcn": one 3x3 layer at ResNet-101 stage-3 size, the size of `layer3.*.conv2` for an 864 x 1600 camera
(256 -> 256 channels on 54 x 100, stride 1, batch --batch), forward + backward of loss = mean(y^2) with the
input requiring grad. The DCN is ModulatedDeformConv2dPack with its offset branch drawn at N(0, 0.01) (offsets
of a few tenths of a pixel, as a trained DCN has); the baseline is nn.Conv2d of the same shape, measured in the
same invocation. Rows: fwd_s, fwd_bwd_s (medians over --repeats after one warm-up), peak_rss_mb and ratio =
DCN / conv.

Part "resnet": forward (no grad, eval, frozen BatchNorm) of the caffe-style ResNet-101 with DCNv2 in stages 3
and 4 (the paper's, from FCOS3D) on 6 cameras of 864 x 1600, in batches of --camera-batch cameras (6 = all at
once; 1 = one camera after another, which bounds the activations' memory to one camera's); the baseline is the
same ResNet-101 without DCN. Rows: forward_s for all 6 cameras (median over --repeats, after one warm-up),
peak_rss_mb, ratio = DCN / plain.

Method. Each row runs in a fresh subprocess with torch.set_num_threads(--threads) so that its memory is its
own: peak_rss_mb is the growth of resource.getrusage(RUSAGE_SELF).ru_maxrss over the row's first (warm-up)
run, i.e. the resident high-water mark the computation adds (tracemalloc cannot see torch's allocations).
loadavg_1m is the 1-minute load average before the row: on a shared 2-core machine rows measured under load are
slower; fastest_s is the minimum over the repeats, cpu_s the process CPU time of the median run (under heavy
load the CPU-time ratio is the one to read: wall time then mostly measures the other processes).
"""

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

STAGE3 = dict(channels=256, height=54, width=100)  # layer3 conv2 of an 864 x 1600 image (stride 16)
IMAGE = (864, 1600)
CAMERAS = 6


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _timed(fn, repeats: int) -> tuple[float, dict]:
    before = _rss_mb()
    t0 = time.perf_counter()
    fn()
    cold = time.perf_counter() - t0
    peak = _rss_mb() - before
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    order = sorted(range(repeats), key=lambda i: walls[i])
    return peak, {"median_s": statistics.median(walls), "fastest_s": min(walls), "cold_s": cold,
                  "cpu_s": cpus[order[len(order) // 2]], "runs_s": [round(w, 4) for w in walls]}  # fmt: skip


def row_dcn(kind: str, batch: int, repeats: int) -> dict:
    from sqs.model.deform_conv import ModulatedDeformConv2dPack

    torch.manual_seed(0)
    c, h, w = STAGE3["channels"], STAGE3["height"], STAGE3["width"]
    if kind == "dcn":
        layer = ModulatedDeformConv2dPack(c, c, 3, padding=1)
        with torch.no_grad():
            layer.conv_offset.weight.normal_(0, 0.01)
    else:
        layer = torch.nn.Conv2d(c, c, 3, padding=1, bias=False)
    x = torch.randn(batch, c, h, w, requires_grad=True)

    def forward():
        with torch.no_grad():
            layer(x)

    def forward_backward():
        layer.zero_grad(set_to_none=True)
        x.grad = None
        layer(x).square().mean().backward()

    peak, fb = _timed(forward_backward, repeats)
    _, fw = _timed(forward, repeats)
    return {"part": "dcn", "layer": kind, "batch": batch, "channels": c, "size": [h, w],
            "fwd_s": fw["median_s"], "fwd_bwd_s": fb["median_s"], "fwd_bwd_fastest_s": fb["fastest_s"],
            "fwd_bwd_cpu_s": fb["cpu_s"], "fwd_bwd_runs_s": fb["runs_s"], "peak_rss_mb": round(peak, 1)}  # fmt: skip


def row_resnet(kind: str, camera_batch: int, repeats: int) -> dict:
    from sqs.model.backbone import FCOS3D_DCN, NO_DCN, ResNet

    torch.manual_seed(0)
    dcn = FCOS3D_DCN if kind == "r101-dcn" else NO_DCN
    net = ResNet(101, norm="frozen", frozen_stages=1, style="caffe", dcn_stages=dcn).eval()
    images = torch.randn(CAMERAS, 3, *IMAGE)

    def forward():
        with torch.no_grad():
            for start in range(0, CAMERAS, camera_batch):
                net(images[start : start + camera_batch])

    peak, fw = _timed(forward, repeats)
    return {"part": "resnet", "backbone": kind, "cameras": CAMERAS, "image": list(IMAGE),
            "camera_batch": camera_batch, "forward_s": fw["median_s"], "forward_fastest_s": fw["fastest_s"],
            "forward_cold_s": fw["cold_s"], "forward_cpu_s": fw["cpu_s"], "forward_runs_s": fw["runs_s"],
            "peak_rss_mb": round(peak, 1)}  # fmt: skip


def child(args) -> None:
    torch.set_num_threads(args.threads)
    if args.row in ("dcn", "conv3x3"):
        out = row_dcn(args.row, args.batch, args.repeats)
    else:
        out = row_resnet(args.row, args.camera_batch, args.repeats)
    print(json.dumps(out))


def run_row(row: str, args) -> dict:
    load = os.getloadavg()[0]
    cmd = [sys.executable, __file__, "--child", row, "--threads", str(args.threads), "--repeats", str(args.repeats),
           "--batch", str(args.batch), "--camera-batch", str(args.camera_batch)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    out.update(threads=args.threads, repeats=args.repeats, loadavg_1m=round(load, 2), torch=torch.__version__)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("dcn", "resnet", "all"), default="all")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1, help="images per DCN-layer row")
    parser.add_argument("--camera-batch", type=int, default=CAMERAS, help="cameras per ResNet forward call")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        args.row = args.child
        child(args)
        return
    if args.part in ("dcn", "all"):
        base, dcn = run_row("conv3x3", args), run_row("dcn", args)
        for row in (base, dcn):
            print(json.dumps(row), flush=True)
        print(json.dumps({"part": "dcn", "ratio_fwd_bwd": dcn["fwd_bwd_s"] / base["fwd_bwd_s"],
                          "ratio_fwd": dcn["fwd_s"] / base["fwd_s"],
                          "ratio_fwd_bwd_cpu": dcn["fwd_bwd_cpu_s"] / base["fwd_bwd_cpu_s"],
                          "ratio_peak_rss": dcn["peak_rss_mb"] / max(base["peak_rss_mb"], 1e-9)}), flush=True)
    if args.part in ("resnet", "all"):
        base, dcn = run_row("r101", args), run_row("r101-dcn", args)
        for row in (base, dcn):
            print(json.dumps(row), flush=True)
        print(json.dumps({"part": "resnet", "ratio_forward": dcn["forward_s"] / base["forward_s"],
                          "ratio_forward_cpu": dcn["forward_cpu_s"] / base["forward_cpu_s"],
                          "ratio_peak_rss": dcn["peak_rss_mb"] / max(base["peak_rss_mb"], 1e-9)}), flush=True)


if __name__ == "__main__":
    main()
