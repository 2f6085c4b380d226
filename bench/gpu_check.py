"""The parts of the GPU check (bench/gpu_check.sh runs them; bench/README.md says what each line means).

    python bench/gpu_check.py PART [--out FILE] [--cpu-dry-run]

PART: env | gsplat-build | dcn | steps | pretrain-timing | parity. Each part appends JSON lines to FILE (default
stdout), one per figure, each with "part"; a part that fails writes {"part": ..., "error": "..."} and the
others still run (gpu_check.sh runs each in its own process under its own time limit). `--cpu-dry-run` runs the
same code on CPU at tiny sizes (the demo / tiny presets, one step), so that the script cannot rot on a machine
without a GPU (tests/test_gpu_check.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import statistics
import sys
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)  # the repository root, for `sqs`

import torch  # noqa: E402

OUT = None  # the JSON-lines file, or None for stdout
DRY = False


def emit(**fields) -> None:
    line = json.dumps(fields, default=str)
    if OUT is None:
        print(line, flush=True)
    else:
        with open(OUT, "a") as f:
            f.write(line + "\n")


def device() -> str:
    return "cpu" if DRY else "cuda"


def sync() -> None:
    if not DRY:
        torch.cuda.synchronize()


def peak() -> dict:
    if DRY:
        return {}
    return {"peak_allocated_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3),
            "peak_reserved_gib": round(torch.cuda.max_memory_reserved() / 2**30, 3)}  # fmt: skip


def reset_peak() -> None:
    if not DRY:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def gpu_tests():
    """tests/test_gpu.py as a module (its batch, parity scene and training step helpers)."""
    sys.path.insert(0, os.path.join(REPO, "tests"))
    spec = importlib.util.spec_from_file_location("gpu_tests", os.path.join(REPO, "tests", "test_gpu.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# -- parts -----------------------------------------------------------------------------------------------------


def part_env() -> None:
    from sqs.model.deform_conv import fused_op, probe_fused

    fields = {"torch": torch.__version__, "cuda": torch.version.cuda, "python": sys.version.split()[0]}
    try:
        import torchvision

        fields["torchvision"] = torchvision.__version__
    except Exception as exc:  # noqa: BLE001
        fields["torchvision"] = f"does not import: {type(exc).__name__}: {exc}"
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        fields.update(gpu=props.name, gpu_memory_gib=round(props.total_memory / 2**30, 1),
                      capability=f"{props.major}.{props.minor}", bf16=torch.cuda.is_bf16_supported(),
                      cudnn=torch.backends.cudnn.version())  # fmt: skip
    try:
        from torchvision.ops import deform_conv2d

        fields["fused_dcn_probe"] = probe_fused(deform_conv2d, torch.device(device())) or "ok"
    except Exception as exc:  # noqa: BLE001
        fields["fused_dcn_probe"] = f"no torchvision op: {type(exc).__name__}"
    fields["fused_dcn_used"] = fused_op(device()) is not None
    emit(part="env", **fields)


def part_gsplat_build() -> None:
    from sqs.model.splat.gsplat_backend import gsplat_extension

    t0 = time.perf_counter()
    problem = gsplat_extension()
    emit(part="gsplat_build", ok=problem is None, seconds=round(time.perf_counter() - t0, 1), problem=problem)


def part_dcn() -> None:
    """A ResNet stage-3 DCN block at the paper pre-training's size (6 cameras of 864 x 1600: 54 x 100, 256
    channels; tiny in the dry run): forward + backward seconds and peak memory, fused vs torch path, fp32 and
    fp16 autocast."""
    from sqs.model.deform_conv import ModulatedDeformConv2dPack, fused_op, modulated_deform_conv2d

    b, c, h, w = (6, 256, 54, 100) if not DRY else (1, 8, 6, 10)
    torch.manual_seed(0)
    conv = ModulatedDeformConv2dPack(c, c, 3, padding=1).to(device())
    with torch.no_grad():
        conv.conv_offset.weight.normal_(0, 0.01)
    x = torch.randn(b, c, h, w, device=device(), requires_grad=True)
    paths = {"torch": False, "fused": True} if fused_op(device()) is not None or DRY else {"torch": False}
    outputs = {}
    for dtype_name, dtype in (("fp32", None), ("fp16", torch.float16)):
        for name, fused in paths.items():
            times = []
            for _ in range(2 if DRY else 5):
                reset_peak()
                sync()
                t0 = time.perf_counter()
                with torch.autocast(device(), dtype=dtype or torch.bfloat16, enabled=dtype is not None and not DRY):
                    offset, mask = conv.offsets_and_mask(x)
                    out = modulated_deform_conv2d(x, offset, mask, conv.weight, None, 1, 1, use_fused=fused)
                out.float().square().mean().backward()
                sync()
                times.append(time.perf_counter() - t0)
            outputs[(dtype_name, name)] = out.detach().float()
            conv.zero_grad(set_to_none=True)
            x.grad = None
            emit(part="dcn", path=name, precision=dtype_name, shape=[b, c, h, w],
                 seconds_median=round(statistics.median(times[1:]), 5), **peak())  # fmt: skip
        if len(paths) == 2:
            a, r = outputs[(dtype_name, "fused")], outputs[(dtype_name, "torch")]
            emit(part="dcn_parity", precision=dtype_name,
                 rel_l2=((a - r).norm() / r.norm().clamp_min(1e-12)).item())  # fmt: skip


def _presets(t):
    rows = t._heads_and_presets()
    if DRY:  # the fastest preset on CPU: the code path, not the figures
        rows = [(h, head, cfg) for h, head, cfg in rows if (h, cfg.preset) == ("detection", "tiny")]
    return rows


def part_steps(precisions: str) -> None:
    """One training step of every preset (tests/test_gpu.py's training_step) at each precision: peak memory."""
    t = gpu_tests()
    for precision in precisions.split(","):
        for head_name, head, cfg in _presets(t):
            try:
                seen = t.training_step(head_name, head, cfg, precision, device(), allow_cpu=DRY,
                                       size=(32, 88) if DRY else None)  # fmt: skip
                emit(part="training_step", **seen)
            except Exception as exc:  # noqa: BLE001 - one preset's failure (an OOM) must not hide the rest
                emit(part="training_step", head=head_name, preset=cfg.preset, precision=precision,
                     error=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")  # fmt: skip
                reset_peak()


def part_pretrain_timing(backends: str, steps: int) -> None:
    """Timed steps of the paper pre-training preset (demo in the dry run), plain and with the memory savers
    (backbone checkpointing, chunked sampling), per renderer backend: median step seconds and peak memory."""
    from sqs.train.pretrain import RECONSTRUCTION
    from sqs.train.pretrain_config import PRESETS

    t = gpu_tests()
    base = PRESETS["demo" if DRY else "paper"]
    if DRY:
        base = dataclasses.replace(base, model=dataclasses.replace(base.model, num_gaussians=200),
                                   loss=dataclasses.replace(base.loss, render_size=(16, 44)))  # fmt: skip
    for backend in backends.split(","):
        if backend == "gsplat":
            from sqs.model.splat.gsplat_backend import gsplat_extension

            problem = gsplat_extension() if not DRY else "dry run: no gsplat on CPU"
            if problem is not None:
                emit(part="pretrain_timing", backend=backend, skipped=problem)
                continue
        for variant in ("plain", "fitted"):
            model_cfg = base.model
            if variant == "fitted":
                model_cfg = dataclasses.replace(model_cfg, grad_checkpoint=True, sampling_chunk=4096)
            cfg = dataclasses.replace(base, model=model_cfg, loss=dataclasses.replace(base.loss, backend=backend))
            try:
                times = []
                for i in range(steps + 1):  # the first step warms up (cuDNN autotuning, allocator)
                    seen = t.training_step("pretrain", RECONSTRUCTION, cfg, "fp32", device(), allow_cpu=DRY,
                                           size=(32, 88) if DRY else None)  # fmt: skip
                    if i:
                        times.append(seen["seconds"])
                emit(part="pretrain_timing", backend=backend, variant=variant, steps=steps,
                     step_seconds_median=round(statistics.median(times or [seen["seconds"]]), 4),  # 0: warm-up
                     **{k: v for k, v in seen.items() if k.startswith("peak")})  # fmt: skip
            except Exception as exc:  # noqa: BLE001
                emit(part="pretrain_timing", backend=backend, variant=variant,
                     error=f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")  # fmt: skip
                reset_peak()


def part_parity() -> None:
    """torch vs gsplat renderer figures (tests/test_gpu.py's scene and figures); in the dry run torch vs itself."""
    t = gpu_tests()
    other = "torch" if DRY else "gsplat"
    if not DRY:
        from sqs.model.splat.gsplat_backend import gsplat_extension

        problem = gsplat_extension()
        if problem is not None:
            emit(part="renderer_parity", skipped=problem)
            return
    kwargs = dict(num=200, width=48, height=32) if DRY else {}
    scene, width, height = t.parity_scene(device=device(), **kwargs)
    ours, our_grads = t.render_and_grads(scene, width, height, "torch")
    theirs, their_grads = t.render_and_grads(scene, width, height, other)
    emit(part="renderer_parity", against=other, **t.parity_figures(ours, our_grads, theirs, their_grads))


def main() -> None:
    global OUT, DRY
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=("env", "gsplat-build", "dcn", "steps", "pretrain-timing", "parity"))
    parser.add_argument("--out", help="JSON-lines file to append to (default: stdout)")
    parser.add_argument("--cpu-dry-run", action="store_true", help="CPU, tiny sizes")
    parser.add_argument("--precisions", default="fp32,bf16,fp16", help="steps: the precisions")
    parser.add_argument("--backends", default="torch,gsplat", help="pretrain-timing: the renderer backends")
    parser.add_argument("--steps", type=int, default=4, help="pretrain-timing: timed steps")
    args = parser.parse_args()
    OUT, DRY = args.out, args.cpu_dry_run
    if not DRY and not torch.cuda.is_available():
        emit(part=args.part, error="no CUDA device")
        sys.exit(1)
    if not DRY:
        torch.backends.cudnn.benchmark = True  # as the training loop sets it on CUDA
    try:
        {"env": part_env, "gsplat-build": part_gsplat_build, "dcn": part_dcn,
         "steps": lambda: part_steps(args.precisions),
         "pretrain-timing": lambda: part_pretrain_timing(args.backends, args.steps),
         "parity": part_parity}[args.part]()  # fmt: skip
    except Exception as exc:  # noqa: BLE001 - the part reports its failure; the script goes on with the next
        emit(part=args.part, error=f"{type(exc).__name__}: {exc}", trace=traceback.format_exc(limit=4))
        sys.exit(1)


if __name__ == "__main__":
    main()
