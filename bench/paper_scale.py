"""One full-size training step of every `paper` preset on CPU, batch 1: seconds, peak memory, parameters; and the
export's bytes per sample at the paper's settings.

    python bench/paper_scale.py [--estimates memory.jsonl] [--limit-gib 10] [--only LABEL ...] [--repeats 1]
                                [--variants plain,fitted] [--skip-export]

Prints JSON lines. The presets, the synthetic full-size sample and the variants (`plain`, and `fitted` with
gradient checkpointing and chunked deformable sampling) are bench/memory.py's: every preset named "paper*" of
the three training stages is picked up by name. Each measurement runs in its own process, one torch thread,
so its peak resident memory (ru_maxrss) is its own.

- memory first: the step's estimate (bench/memory.py's `estimate_gib`, read from `--estimates`, a file of its
  JSON lines, or measured here). A step whose estimate plus the forward's own resident memory is over
  `--limit-gib` is not run (this machine's 24 GiB are shared), and its line says so, with the estimate.
- step (`bench: paper_step`): forward, loss, backward and one AdamW step (sqs.train.optim.build_optimizer, the
  preset's LR groups) on the full-size synthetic sample; `seconds` is the median over `--repeats` steps after
  none (a full-size step takes minutes here: no warm-up), `peak_rss_gib` the process's peak, `params` and
  `trainable` the counts, `encoder_forward_tflop` the image encoder's forward FLOPs (`encoder_tflop`, for
  extrapolating to GPUs). The baseline in the same run is the stage's `demo` preset at its own size, and
  `ratio` = paper seconds / demo seconds.
- export (`bench: paper_export_bytes`): one sample's query store at the paper's settings (K = 25,600, D = 128,
  SH degree 3), written with the export's layout, dtypes and codec (sqs/infer/export.py) from synthetic values
  (sqs/infer/export_precision.py: N(0, 1) features, which compress about as little as real ones), for 1 and 2
  views and a kept share of 1.0 (the opacity filter's share is a trained model's property: bytes scale with it),
  beside the all-float32-geometry layout of format 1.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import memory  # noqa: E402  bench/memory.py: presets, synthetic sample, estimates

GIB = 1 << 30


def demo_case(case: memory.Case) -> memory.Case:
    """The same stage's `demo` preset (the baseline), in the same mode."""
    from sqs.train import finetune_detection_config as det
    from sqs.train import finetune_occupancy_config as occ
    from sqs.train import pretrain_config as pre

    if case.stage == "pretrain":
        return memory.Case("pretrain", "demo", pre.PRESETS["demo"])
    if case.stage == "finetune_occupancy":
        return memory.Case(case.stage, "demo", occ.OccupancyFinetuneConfig(preset="demo", mode="sqs"))
    return memory.Case(case.stage, "demo", det.DetectionFinetuneConfig(preset="demo", mode="sqs"))


def step_seconds(case: memory.Case, repeats: int) -> dict:
    """Median seconds of `repeats` full training steps of `case`, with the process's peak RSS."""
    import torch

    from sqs.train.optim import build_optimizer

    torch.set_num_threads(1)
    model, step, batch = memory.build(case)
    optimizer = build_optimizer(model, case.cfg.lr, case.cfg.weight_decay, case.cfg.backbone_lr_mult)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        terms, _ = step(model, batch)
        optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
        if not torch.isfinite(terms["loss"]):
            raise RuntimeError(f"{case.label}: non-finite loss")
    return {"seconds": round(statistics.median(times), 2), "runs": repeats,
            "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20), 2),
            "params": sum(p.numel() for p in model.parameters()),
            "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad)}  # fmt: skip


def encoder_tflop(case: memory.Case) -> float:
    """Forward TFLOP (2 x multiply-adds, torch.utils.flop_counter) of the image encoder (ResNet + FPN) on one
    sample's six cameras, counted on the `meta` device (the encoder's shapes do not depend on values); the
    decoder, the interaction and the renderer are not in it."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from sqs.model.image_encoder import ImageEncoder

    m = case.cfg.model
    with torch.device("meta"):
        encoder = ImageEncoder(m.depth, m.embed_dims, m.fpn_strides, m.backbone_norm, m.frozen_stages,
                               getattr(m, "backbone_style", "pytorch"))  # fmt: skip
        images = torch.zeros(1, memory.CAMERAS, *memory.image_size(case), 3, dtype=torch.uint8)
    counter = FlopCounterMode(display=False)
    with counter:
        encoder.encode_images(images)
    return round(counter.get_total_flops() / 1e12, 3)


def child(args: list[str]) -> dict:
    """Run this file with `args` in a fresh process; its one JSON line, or an error line."""
    run = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if run.returncode:
        tail = run.stderr.strip().splitlines()
        return {"error": tail[-1] if tail else f"exit {run.returncode}"}
    return json.loads(run.stdout.strip().splitlines()[-1])


def export_bytes() -> list[dict]:
    """One paper-size sample's store on disk, 1 and 2 views, this format and format 1's float32 geometry."""
    import numpy as np
    import zarr
    from zarr.codecs import ZstdCodec

    from sqs.infer.export import _store_arrays, store_bytes
    from sqs.infer.export_precision import PAPER_COUNT, synthetic_export

    sample = synthetic_export(PAPER_COUNT)
    sample["index"] = np.arange(PAPER_COUNT)
    out = []
    for views in (1, 2):
        for layout in ("format 2", "format 1 (float32 geometry)"):
            specs = _store_arrays(views, PAPER_COUNT, sample["colors"].shape[1], sample["feats"].shape[1])
            if layout != "format 2":
                wide = ("scales", "quats", "opacities")
                specs = {k: (s, "float32" if k in wide else d) for k, (s, d) in specs.items()}
            with tempfile.TemporaryDirectory() as tmp:
                group = zarr.open_group(f"{tmp}/s.zarr", mode="w", zarr_format=3)
                raw = 0
                for name, (shape, dtype) in specs.items():
                    array = group.create_array(name, shape=(1, *shape), dtype=dtype, chunks=(1, *shape),
                                               compressors=ZstdCodec(level=3), fill_value=0)  # fmt: skip
                    value = np.full(shape, PAPER_COUNT) if name == "count" else np.stack([sample[name]] * views)
                    array[0] = value.reshape(shape).astype(dtype)
                    raw += int(np.prod(shape)) * np.dtype(dtype).itemsize
                out.append({"bench": "paper_export_bytes", "layout": layout, "views": views,
                            "gaussians": PAPER_COUNT, "kept_share": 1.0, "raw_bytes": raw,
                            "stored_bytes": store_bytes(Path(tmp) / "s.zarr")})  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--estimates", type=Path, help="bench/memory.py's JSON lines (else measured here)")
    parser.add_argument("--limit-gib", type=float, default=10.0)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--variants", default="plain,fitted")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--skip-export", action="store_true")
    parser.add_argument("--step", nargs=3, metavar=("LABEL", "VARIANT", "REPEATS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    cases = {c.label: c for c in memory.paper_cases()}
    if args.step:  # child process: one measured step
        label, variant, repeats = args.step
        base = cases[label]
        case = demo_case(base) if variant == "demo" else dict(memory.variants_of(base, [variant]))[variant]
        print(json.dumps(step_seconds(case, int(repeats))), flush=True)
        return
    known = {}
    if args.estimates:
        for line in args.estimates.read_text().splitlines():
            row = json.loads(line)
            if row.get("bench") == "memory" and "estimate_gib" in row:
                known[(row["preset"], row["variant"])] = row
    for label, case in cases.items():
        if args.only and label not in args.only:
            continue
        baseline = None
        for variant, _ in memory.variants_of(case, args.variants.split(",")):
            est = known.get((label, variant)) or child_memory(label, variant)
            line = {"bench": "paper_step", "preset": label, "variant": variant, "image_hw": est.get("image_hw"),
                    "estimate_gib": est.get("estimate_gib"), "forward_rss_gib": est.get("forward_rss_gib"),
                    "params": est.get("params"), "trainable": est.get("trainable"),
                    "encoder_forward_tflop": encoder_tflop(case)}  # fmt: skip
            needed = (est.get("estimate_gib") or 0) + (est.get("forward_rss_gib") or 0)
            if "error" in est or needed > args.limit_gib:
                line.update(run=False, reason=est.get("error") or f"estimate {est['estimate_gib']} GiB + forward "
                            f"{est['forward_rss_gib']} GiB over the {args.limit_gib} GiB limit on this machine")
                print(json.dumps(line), flush=True)
                continue
            if baseline is None:
                baseline = child(["--step", label, "demo", str(args.repeats)])
            line.update(run=True, **child(["--step", label, variant, str(args.repeats)]))
            line.update(baseline="demo", baseline_seconds=baseline.get("seconds"),
                        baseline_peak_rss_gib=baseline.get("peak_rss_gib"))  # fmt: skip
            if line.get("seconds") and baseline.get("seconds"):
                line["ratio"] = round(line["seconds"] / baseline["seconds"], 1)
            print(json.dumps(line), flush=True)
    if not args.skip_export:
        for line in export_bytes():
            print(json.dumps(line), flush=True)


def child_memory(label: str, variant: str) -> dict:
    run = subprocess.run([sys.executable, str(HERE / "memory.py"), "--one", label, variant], capture_output=True,
                         text=True)  # fmt: skip
    if run.returncode:
        tail = run.stderr.strip().splitlines()
        return {"error": tail[-1] if tail else f"exit {run.returncode}"}
    return json.loads(run.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
