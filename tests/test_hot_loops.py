"""Issue 29's hot loops, held on CPU: SparseBEV's feature table built once per forward (the same outputs and
gradients as one per layer and frame, and one table saved)."""

import dataclasses
import importlib.util
from pathlib import Path

import pytest
import torch

from sqs.model.box_coder import encode_boxes
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS
from sqs.model.interaction import PretrainedQueries, gaussian_params

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def bench_module():
    """bench/sparsebev_table.py: the path before the shared table (`previous_path`) and the measurement."""
    spec = importlib.util.spec_from_file_location("sparsebev_table", REPO / "bench" / "sparsebev_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rig(frames: int, cameras: int = 2):
    """intrinsics (1, T C, 3, 3), cam2lidar (1, T C, 4, 4): C cameras looking forward and left, each frame's
    moved back by 2 m along x per frame."""
    K = torch.tensor([[60.0, 0, 48], [0, 60.0, 32], [0, 0, 1]])
    base = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera x right, y down, z forward -> LiDAR
    intrinsics, cam2lidar = [], []
    for t in range(frames):
        for c in range(cameras):
            yaw = torch.tensor(c * torch.pi / 2)
            rz = torch.tensor([[yaw.cos(), -yaw.sin(), 0], [yaw.sin(), yaw.cos(), 0], [0, 0, 1.0]])
            m = torch.eye(4)
            m[:3, :3] = rz @ base
            m[0, 3] = -2.0 * t
            intrinsics.append(K)
            cam2lidar.append(m)
    return torch.stack(intrinsics)[None], torch.stack(cam2lidar)[None]


def pretrained(pc_range, g=48, dims=8):
    gen = torch.Generator().manual_seed(3)
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    means = lo + torch.rand(1, g, 3, generator=gen) * (hi - lo)
    params = gaussian_params(means, torch.rand(1, g, 3, generator=gen), torch.randn(1, g, 4, generator=gen),
                             torch.rand(1, g, generator=gen), torch.rand(1, g, 3, generator=gen), pc_range)  # fmt: skip
    mask = torch.rand(1, g, generator=gen) > 0.2
    return PretrainedQueries(torch.randn(1, g, dims, generator=gen), params, means, mask)


def run_detector(model, images, intrinsics, cam2lidar, time_diff, targets, queries):
    """Outputs and gradients (images, every parameter) of one training forward + backward, fixed draws."""
    model.zero_grad(set_to_none=True)
    images = images.clone().requires_grad_()
    torch.manual_seed(7)  # dropout and denoising noise
    out = model(images, intrinsics, cam2lidar, targets, queries, time_diff)
    loss = out.logits.square().mean() + out.boxes.square().mean() + out.dn_logits.mean() + out.dn_boxes.mean()
    loss.backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return [out.logits, out.boxes, out.dn_logits, out.dn_boxes], images.grad, grads


@pytest.mark.parametrize("frames, interacts", [(1, False), (3, True)])
def test_one_feature_table_per_forward_equals_one_per_layer_and_frame(frames, interacts):
    from sqs.model.interaction_config import InteractionConfig

    tiny = PRESETS["tiny"]
    cfg = dataclasses.replace(tiny, num_frames=frames, image_size=(64, 96), num_layers=3,
                              interaction=dataclasses.replace(tiny.interaction, enabled=interacts, gaussian_dims=8)
                              if interacts else InteractionConfig())  # fmt: skip
    torch.manual_seed(0)
    model = SparseBEVDetector(cfg).train()
    intrinsics, cam2lidar = rig(frames)
    images = torch.rand(1, intrinsics.shape[1], 64, 96, 3)
    time_diff = torch.arange(frames, dtype=torch.float32)[None] * 0.5 if frames > 1 else None
    boxes = encode_boxes(torch.tensor([[15.0, 1.0, 0.0], [3.0, 12.0, -0.5]]), torch.full((2, 3), 2.0),
                         torch.tensor([0.3, 1.2]), torch.tensor([[1.0, 0.5], [0.0, -2.0]]))  # fmt: skip
    targets = [{"labels": torch.tensor([0, 3]), "boxes": boxes}]
    queries = pretrained(cfg.pc_range) if interacts else None
    shared = run_detector(model, images, intrinsics, cam2lidar, time_diff, targets, queries)
    with bench_module().previous_path():
        previous = run_detector(model, images, intrinsics, cam2lidar, time_diff, targets, queries)
    torch.testing.assert_close(shared[0], previous[0])  # logits and boxes, matching and denoising queries
    torch.testing.assert_close(shared[1], previous[1])  # the images' gradient, through every frame's maps
    assert shared[2].keys() == previous[2].keys() and len(shared[2]) > 50
    torch.testing.assert_close(shared[2], previous[2])
    assert shared[1].abs().sum() > 0


def test_autograd_saves_one_table_per_forward():
    """The decoder's saved bytes (bench/memory.py's SavedBytes accounting) drop by num_layers x T - 1 frame
    tables, i.e. by num_layers - 1 whole tables: one table is saved, not one per layer and frame."""
    bench = bench_module()
    line = bench.measure("tiny_4f", "tiny", {"num_frames": 4, "image_size": (32, 64), "num_layers": 3})
    table = line["table_mib"]
    drop = line["decoder_saved_mib_before"] - line["decoder_saved_mib_after"]
    assert line["layers"] == 3 and line["frames"] == 4 and line["max_abs_diff"] == 0.0
    assert drop == pytest.approx((line["layers"] - 1) * table, rel=0.02, abs=0.02), line
    assert line["decoder_ratio"] > 1 and line["ratio"] > 1
