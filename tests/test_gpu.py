"""The GPU check (`pytest -m gpu tests/test_gpu.py`, a few minutes on one GPU; skipped without CUDA).

1. The torch and gsplat renderer backends agree on CUDA in RGB, depth, alpha and the gradient of every input, with
   SH degree 3 colours, a background, the training near/far planes (0.1 / 64 m) and a batch of samples
   (skipped when gsplat's CUDA extension does not load). Tolerances (sqs/model/splat/torch_backend.py vs gsplat's
   --use_fast_math kernels; a pixel at the T <= 1e-4 stop may keep one Gaussian more or less, < 1e-4 of a colour):
   images: mean |Δ| <= 1e-4 and max |Δ| <= 1e-2 (depth: relative to the mean depth); gradients: relative L2
   error <= 1e-2 and cosine >= 0.9999 per input.
2. One optimiser step of every preset of every training head (pre-training, occupancy, detection; scratch mode)
   on CUDA at the preset's input size, batch 1, in float32 and under bfloat16 autocast: finite loss terms,
   finite gradients, and most trainable weights moved by the step; the peak memory of each is printed.
"""

import dataclasses
import math

import pytest
import torch

from sqs.model.splat import render
from sqs.model.splat.gsplat_backend import gsplat_extension
from sqs.train.optim import build_optimizer

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]

GRADS = ("means", "quats", "scales", "opacities", "colors")


def parity_scene(batch=2, num=4000, cams=3, width=320, height=192, seed=0):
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
    return {k: v.cuda() for k, v in scene.items()}, width, height


def render_and_grads(scene, width, height, backend):
    leaves = {k: v.clone().requires_grad_(k in GRADS) for k, v in scene.items()}
    out = render(**leaves, width=width, height=height, near=0.1, far=64.0, backend=backend)
    w = torch.linspace(0.5, 1.5, out.alpha.numel(), device="cuda").view(out.alpha.shape)
    loss = (out.rgb.sum(-1) * w).sum() + (0.05 * out.depth * w).sum() + (out.alpha * w.flip(-1)).sum()
    loss.backward()
    return out, {k: leaves[k].grad for k in GRADS}


def test_torch_and_gsplat_backends_agree_in_images_and_every_gradient():
    problem = gsplat_extension()
    if problem is not None:
        pytest.skip(problem)
    scene, width, height = parity_scene()
    ours, our_grads = render_and_grads(scene, width, height, "torch")
    theirs, their_grads = render_and_grads(scene, width, height, "gsplat")
    assert theirs.alpha.shape == ours.alpha.shape == (2, 3, height, width)
    assert 0.3 < ours.alpha.mean() < 0.99  # a scene with both open sky and saturated pixels
    depth_scale = theirs.depth.abs().mean()
    for name, a, b, scale in (("rgb", ours.rgb, theirs.rgb, 1.0), ("alpha", ours.alpha, theirs.alpha, 1.0),
                              ("depth", ours.depth, theirs.depth, depth_scale)):  # fmt: skip
        diff = (a - b).abs() / scale
        assert diff.mean() <= 1e-4 and diff.max() <= 1e-2, (name, diff.mean().item(), diff.max().item())
    for name in GRADS:
        a, b = our_grads[name].flatten(), their_grads[name].flatten()
        assert torch.isfinite(a).all() and torch.isfinite(b).all(), name
        rel = (a - b).norm() / b.norm().clamp_min(1e-12)
        cos = torch.nn.functional.cosine_similarity(a, b, dim=0)
        assert rel <= 1e-2 and cos >= 0.9999, (name, rel.item(), cos.item())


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


def _batch(head_name: str, cfg, size):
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
    return {k: (v.cuda() if isinstance(v, torch.Tensor) else [{n: t.cuda() for n, t in d.items()} for d in v])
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


@pytest.mark.parametrize("precision", [None, torch.bfloat16], ids=["fp32", "bf16"])
def test_one_training_step_of_every_preset_on_cuda(precision):
    done = []
    for head_name, head, cfg in _heads_and_presets():
        torch.manual_seed(0)
        model, _ = head.build(cfg, None)
        model.cuda().train()
        size = getattr(cfg, "input_size", None) or cfg.model.image_size
        batch = _batch(head_name, cfg, size)
        step = head.losses(cfg, model)
        trainable = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
        optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult,
                                    name_mults=head.name_mults(cfg))
        with torch.autocast("cuda", dtype=precision or torch.bfloat16, enabled=precision is not None):
            terms, _ = step(model, batch)
        bad = [k for k, v in terms.items() if v is not None and not torch.isfinite(v)]
        assert not bad, (head_name, cfg.preset, bad)
        terms["loss"].backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(torch.isfinite(g).all() for g in grads), (head_name, cfg.preset)
        optimizer.step()
        moved = sum(not torch.equal(p.detach(), trainable[n]) for n, p in model.named_parameters() if n in trainable)
        assert moved > 0.5 * len(trainable), (head_name, cfg.preset, moved, len(trainable))
        done.append((head_name, cfg.preset, torch.cuda.max_memory_allocated() / 2**30))
        del model, optimizer, batch, terms, grads
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    print("\n".join(f"{h} {p}: peak {gib:.1f} GiB" for h, p, gib in done))
    assert {h for h, _, _ in done} == {"pretrain", "occupancy", "detection"}
