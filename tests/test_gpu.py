"""The GPU check (`pytest -m gpu tests/test_gpu.py`, a few minutes on one GPU; skipped without CUDA;
bench/gpu_check.sh runs it with everything else the GPU machine should measure).

1. The torch and gsplat renderer backends agree on CUDA in RGB, depth, alpha and the gradient of every input, with
   SH degree 3 colours, a background, the training near/far planes (0.1 / 64 m) and a batch of samples
   (skipped when gsplat's CUDA extension does not load). Tolerances (sqs/model/splat/torch_backend.py vs gsplat's
   --use_fast_math kernels): images: mean |Δ| <= 1e-4, the 99.9th percentile of |Δ| <= 1e-2 and at most 0.1% of
   pixels beyond 1e-2 (depth: relative to the mean depth). No bound on the largest pixel: a Gaussian at 60 m
   whose alpha crosses the 1/255 skip threshold in one backend and not the other (or a pixel that keeps one
   Gaussian more at the T < 1e-4 stop) moves that pixel's depth by about 0.24 m, legitimately. Gradients: relative
   L2 error <= 1e-2 and cosine >= 0.9999 per input.
2. One optimiser step of every preset of every training head (pre-training, occupancy, detection; scratch mode)
   on CUDA at the preset's input size, batch 1, through the training loop's MixedPrecision in float32, bfloat16
   and float16 (the recipe's autocast scope and loss scale; fp16 with the scaler, an overflow skipping the
   step as the loop does): finite loss terms, finite gradients, and most trainable weights moved by the step;
   the peak memory of each is printed, and written as JSON lines to $SQS_GPU_REPORT when that is set.
"""

import dataclasses
import json
import math
import os
import time

import pytest
import torch

from sqs.model.splat import render
from sqs.model.splat.gsplat_backend import gsplat_extension
from sqs.train.mixed_precision import MixedPrecision
from sqs.train.optim import build_optimizer, clip_gradients

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]

GRADS = ("means", "quats", "scales", "opacities", "colors")


def report(**fields) -> None:
    """One JSON line to $SQS_GPU_REPORT (bench/gpu_check.sh reads them), if set."""
    path = os.environ.get("SQS_GPU_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(fields) + "\n")


def parity_scene(batch=2, num=4000, cams=3, width=320, height=192, seed=0, device="cuda"):
    """Gaussians 0.1-70 m in front of `cams` cameras (some beyond far, some behind near), SH degree 3."""
    gen = torch.Generator().manual_seed(seed)
    dist = 0.05 + 70 * torch.rand(batch, num, generator=gen) ** 2  # dense near the cameras, a few past far
    lateral = (torch.rand(batch, num, 2, generator=gen) - 0.5) * dist[..., None]
    means = torch.stack([dist, lateral[..., 0], 0.4 * lateral[..., 1]], -1)
    view = torch.tensor([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # looking along +x
    viewmats = view.repeat(batch, cams, 1, 1)
    viewmats[:, :, 0, 3] = torch.linspace(-0.5, 0.5, cams)
    f = 0.8 * width
    Ks = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]]).repeat(batch, cams, 1, 1)
    scene = dict(means=means, quats=torch.randn(batch, num, 4, generator=gen),
                 scales=torch.exp(torch.randn(batch, num, 3, generator=gen) * 0.5 - 2.0) * (1 + dist[..., None] / 10),
                 opacities=torch.rand(batch, num, generator=gen),
                 colors=0.4 * torch.randn(batch, num, 16, 3, generator=gen),
                 viewmats=viewmats, Ks=Ks, background=torch.rand(batch, cams, 3, generator=gen))  # fmt: skip
    return {k: v.to(device) for k, v in scene.items()}, width, height


def render_and_grads(scene, width, height, backend):
    leaves = {k: v.clone().requires_grad_(k in GRADS) for k, v in scene.items()}
    out = render(**leaves, width=width, height=height, near=0.1, far=64.0, backend=backend)
    w = torch.linspace(0.5, 1.5, out.alpha.numel(), device=out.alpha.device).view(out.alpha.shape)
    loss = (out.rgb.sum(-1) * w).sum() + (0.05 * out.depth * w).sum() + (out.alpha * w.flip(-1)).sum()
    loss.backward()
    return out, {k: leaves[k].grad for k in GRADS}


IMAGE_MEAN, IMAGE_Q999, IMAGE_OUTLIER, IMAGE_OUTLIER_SHARE = 1e-4, 1e-2, 1e-2, 1e-3
GRAD_REL, GRAD_COS = 1e-2, 0.9999


def parity_figures(ours, our_grads, theirs, their_grads) -> dict:
    """{image or input name: its difference figures} between two renders (module docstring, item 1)."""
    figures = {}
    depth_scale = theirs.depth.abs().mean()
    for name, a, b, scale in (("rgb", ours.rgb, theirs.rgb, 1.0), ("alpha", ours.alpha, theirs.alpha, 1.0),
                              ("depth", ours.depth, theirs.depth, depth_scale)):  # fmt: skip
        diff = ((a - b).abs() / scale).flatten().double()
        figures[name] = {"mean": diff.mean().item(), "q999": torch.quantile(diff, 0.999).item(),
                         "outlier_share": (diff > IMAGE_OUTLIER).double().mean().item(),
                         "max": diff.max().item()}  # fmt: skip
    for name in GRADS:
        a, b = our_grads[name].flatten(), their_grads[name].flatten()
        figures[name] = {"finite": bool(torch.isfinite(a).all() and torch.isfinite(b).all()),
                         "rel": ((a - b).norm() / b.norm().clamp_min(1e-12)).item(),
                         "cos": torch.nn.functional.cosine_similarity(a, b, dim=0).item()}  # fmt: skip
    return figures


def test_torch_and_gsplat_backends_agree_in_images_and_every_gradient():
    problem = gsplat_extension()
    if problem is not None:
        pytest.skip(problem)
    scene, width, height = parity_scene()
    ours, our_grads = render_and_grads(scene, width, height, "torch")
    theirs, their_grads = render_and_grads(scene, width, height, "gsplat")
    assert theirs.alpha.shape == ours.alpha.shape == (2, 3, height, width)
    assert 0.3 < ours.alpha.mean() < 0.99  # a scene with both open sky and saturated pixels
    figures = parity_figures(ours, our_grads, theirs, their_grads)
    report(part="renderer_parity", **figures)
    for name in ("rgb", "alpha", "depth"):
        f = figures[name]
        assert f["mean"] <= IMAGE_MEAN and f["q999"] <= IMAGE_Q999 and f["outlier_share"] <= IMAGE_OUTLIER_SHARE, \
            (name, f)
    for name in GRADS:
        f = figures[name]
        assert f["finite"] and f["rel"] <= GRAD_REL and f["cos"] >= GRAD_COS, (name, f)


def _cameras(n: int, height: int, width: int):
    f = 0.7 * width
    intrinsics = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]).repeat(1, n, 1, 1)
    cam2lidar = torch.eye(4).repeat(1, n, 1, 1)
    optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for i in range(n):
        a = 2 * math.pi * i / n
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        cam2lidar[0, i, :3, :3] = yaw @ optical
    cam2lidar[0, :, 2, 3] = 1.6
    return intrinsics, cam2lidar


def _batch(head_name: str, cfg, size, device="cuda"):
    from sqs.model.box_coder import encode_boxes

    h, w = size
    gen = torch.Generator().manual_seed(0)
    intrinsics, cam2lidar = _cameras(6, h, w)
    batch = {"images": torch.randint(0, 256, (1, 6, h, w, 3), dtype=torch.uint8, generator=gen),
             "intrinsics": intrinsics, "cam2lidar": cam2lidar}  # fmt: skip
    if head_name == "pretrain":
        depth = torch.rand(1, 6, h, w, generator=gen) * 60
        batch["depth"] = depth * (torch.rand(1, 6, h, w, generator=gen) < 0.05)  # sparse LiDAR-like returns
    elif head_name == "occupancy":
        occupancy = torch.zeros(1, 200, 200, 16, dtype=torch.uint8)
        occupancy[0, 80:120, 90:110, 2:6] = 4
        occupancy[0, :, :, :2] = 11
        batch["occupancy"] = occupancy
    else:
        boxes = encode_boxes(torch.tensor([[10.0, 2, 0], [-5, 8, 1]]), torch.tensor([[2.0, 4.5, 1.6], [0.7, 0.7, 1.7]]),
                             torch.tensor([0.3, -1.0]), torch.tensor([[1.0, 0], [0, 0]]))  # fmt: skip
        batch["targets"] = [{"labels": torch.tensor([0, 7]), "boxes": boxes}]
        frames = cfg.model.num_frames  # the keyframe's six cameras, then each past frame's, 0.5 s apart
        if frames > 1:
            batch["images"] = torch.randint(0, 256, (1, 6 * frames, h, w, 3), dtype=torch.uint8, generator=gen)
            batch["intrinsics"] = intrinsics.repeat(1, frames, 1, 1)
            batch["cam2lidar"] = cam2lidar.repeat(1, frames, 1, 1)
            batch["time_diff"] = torch.arange(frames, dtype=torch.float32)[None] * 0.5
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else [{n: t.to(device) for n, t in d.items()} for d in v])
            for k, v in batch.items()}  # fmt: skip


def _heads_and_presets():
    from sqs.train.finetune_detection import DETECTION
    from sqs.train.finetune_detection_config import PRESETS as DETECTION_PRESETS
    from sqs.train.finetune_occupancy import OCCUPANCY
    from sqs.train.finetune_occupancy_config import PRESETS as OCCUPANCY_PRESETS
    from sqs.train.pretrain import RECONSTRUCTION
    from sqs.train.pretrain_config import PRESETS as PRETRAIN_PRESETS

    def scratch(c):  # random weights where a paper preset names a checkpoint this machine does not have
        return dataclasses.replace(c, mode="scratch", backbone_weights=c.backbone_weights or "random")

    rows = [("pretrain", RECONSTRUCTION, cfg) for cfg in PRETRAIN_PRESETS.values()]
    rows += [("occupancy", OCCUPANCY, scratch(c)) for c in OCCUPANCY_PRESETS.values()]
    rows += [("detection", DETECTION, scratch(c)) for c in DETECTION_PRESETS.values()]
    return rows


def training_step(head_name, head, cfg, precision: str, device="cuda", allow_cpu=False, size=None) -> dict:
    """One optimiser step of `cfg` as the training loop takes it (MixedPrecision with the recipe's autocast scope
    and loss scale at `precision`), batch 1 at the preset's input size (or `size`). Returns what it saw: the
    non-finite terms, whether the gradients were finite, the moved share of trainable weights, the loss scale,
    the step's seconds and (on CUDA) the peak allocated / reserved memory in GiB."""
    torch.manual_seed(0)
    if device != "cpu":
        torch.cuda.reset_peak_memory_stats()
    model, _ = head.build(cfg, None)
    model.to(device).train()
    amp = MixedPrecision(precision, torch.device(device), loss_scale=cfg.loss_scale, scope=cfg.autocast_scope,
                         allow_cpu=allow_cpu)  # fmt: skip
    model = amp.prepare(model)
    size = size or getattr(cfg, "input_size", None) or cfg.model.image_size
    batch = _batch(head_name, cfg, size, device)
    step = head.losses(cfg, model)
    trainable = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult, name_mults=head.name_mults(cfg))
    t0 = time.perf_counter()
    with amp.autocast():
        terms, _ = step(model, batch)
    bad = [k for k, v in terms.items() if v is not None and not torch.isfinite(v)]
    amp.backward(terms["loss"])
    amp.unscale(optimizer)
    grad_norm = clip_gradients(model.parameters(), cfg.clip_grad_norm)
    overflowed = amp.overflowed(0, terms, grad_norm)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    finite = bool(grads) and all(bool(torch.isfinite(g).all()) for g in grads)
    amp.step(optimizer)
    amp.update()
    if device != "cpu":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    moved = sum(not torch.equal(p.detach(), trainable[n]) for n, p in model.named_parameters() if n in trainable)
    out = {"head": head_name, "preset": cfg.preset, "precision": precision, "scope": cfg.autocast_scope,
           "loss_scale": amp.loss_scale, "bad_terms": bad, "overflowed": overflowed, "finite_grads": finite,
           "moved": moved / max(len(trainable), 1), "loss": float(terms["loss"].detach()), "seconds": seconds}  # fmt: skip
    if device != "cpu":
        out["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / 2**30
        out["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / 2**30
    del model, optimizer, batch, terms, grads, trainable
    if device != "cpu":
        torch.cuda.empty_cache()
    return out


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_one_training_step_of_every_preset_on_cuda(precision):
    done = []
    for head_name, head, cfg in _heads_and_presets():
        seen = training_step(head_name, head, cfg, precision)
        report(part="training_step", **seen)
        done.append(seen)
        where = (head_name, cfg.preset, precision)
        assert not seen["bad_terms"], (where, seen["bad_terms"])
        assert not seen["overflowed"], where  # one step from init at the scale of 512 overflows nowhere
        assert seen["finite_grads"], where
        assert seen["moved"] > 0.5, (where, seen["moved"])
    print("\n".join(f"{d['head']} {d['preset']} {precision}: peak {d['peak_allocated_gib']:.1f} GiB allocated, "
                    f"{d['peak_reserved_gib']:.1f} reserved, {d['seconds']:.2f} s" for d in done))
    assert {d["head"] for d in done} == {"pretrain", "occupancy", "detection"}
