"""Issue 29's hot loops, held on CPU: SparseBEV's feature table built once per forward (the same outputs and
gradients as one per layer and frame, and one table saved), the neighbour search without per-block host syncs
(the same answers), pinned batches copied with non_blocking, and cudnn.benchmark on CUDA only."""

import dataclasses
import importlib.util
from pathlib import Path

import pytest
import torch

from sqs.model import interaction
from sqs.model.box_coder import encode_boxes
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS
from sqs.model.interaction import PretrainedQueries, _knn_dense, _morton, gaussian_params, knn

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


# -- the neighbour search ---------------------------------------------------------------------------------------


@torch.no_grad()
def knn_before(query_pos, points, k, mask=None, chunk=256):
    """sqs.model.interaction.knn before issue 29: three host syncs per block of queries."""
    b, q = query_pos.shape[:2]
    g = points.shape[1]
    kk = min(k, g)
    idx = torch.zeros(b, q, kk, dtype=torch.long)
    dist = torch.full((b, q, kk), float("inf"), dtype=query_pos.dtype)
    for bi in range(b):
        keep = torch.arange(g) if mask is None else mask[bi].nonzero().squeeze(1)
        pts, qs = points[bi, keep], query_pos[bi]
        kv = min(kk, pts.shape[0])
        if kv == 0 or q == 0:
            continue
        d2 = torch.empty(q, kv, dtype=qs.dtype)
        found = torch.empty(q, kv, dtype=torch.long)
        sample = qs[torch.linspace(0, q - 1, min(q, 64)).long()]
        _, sample_d2 = _knn_dense(sample, pts, kv, 64)
        radius = sample_d2[:, -1].sqrt().quantile(0.9) if sample.shape[0] > 1 else sample_d2[:, -1].sqrt().max()
        lo_all = qs.min(0).values
        cell = (qs.max(0).values - lo_all).max().clamp_min(1e-6) / 1023
        order = _morton(((qs - lo_all) / cell).long().clamp(0, 1023)).argsort()
        redo = []
        for start in range(0, q, chunk):
            rows = order[start:start + chunk]
            a = qs[rows]
            lo, hi = a.min(0).values - radius, a.max(0).values + radius
            inside = ((pts >= lo) & (pts <= hi)).all(-1).nonzero().squeeze(1)
            if inside.numel() < kv:
                redo.append(rows)
                continue
            near, near_d2 = _knn_dense(a, pts[inside], kv, chunk)
            margin = torch.minimum(a - lo, hi - a).min(-1).values
            exact = near_d2[:, -1] <= margin.square()
            found[rows], d2[rows] = inside[near], near_d2
            if not exact.all():
                redo.append(rows[~exact])
        if redo:
            rows = torch.cat(redo)
            found[rows], d2[rows] = _knn_dense(qs[rows], pts, kv, chunk)
        idx[bi, :, :kv] = keep[found]
        dist[bi, :, :kv] = d2.sqrt()
    return idx, dist, torch.isfinite(dist)


def scene(b, q, g, seed):
    gen = torch.Generator().manual_seed(seed)
    extent = torch.tensor([100.0, 100.0, 8.0])
    blob = torch.randn(b, g // 4, 3, generator=gen) * 0.5  # clusters and far queries: some blocks fail the test
    points = torch.cat([torch.rand(b, g - g // 4, 3, generator=gen) * extent - extent / 2, blob], 1)
    far = torch.rand(b, q // 8, 3, generator=gen) * 400 - 200
    queries = torch.cat([torch.rand(b, q - q // 8, 3, generator=gen) * extent - extent / 2, far], 1)
    return queries, points, torch.rand(b, g, generator=gen) > 0.3


@pytest.mark.parametrize("b, q, g, k, chunk, masked", [(2, 300, 500, 16, 32, True), (1, 257, 400, 5, 256, False),
                                                      (2, 40, 12, 16, 8, True), (1, 900, 2000, 8, 64, True)])
def test_knn_answers_as_it_did_with_a_sync_per_block(b, q, g, k, chunk, masked, monkeypatch):
    queries, points, mask = scene(b, q, g, seed=q + g)
    mask = mask if masked else None
    want = knn_before(queries, points, k, mask, chunk)
    got = knn(queries, points, k, mask, chunk)
    for x, y in zip(got, want):
        assert torch.equal(x, y)
    monkeypatch.setattr(interaction, "CANDIDATE_MASK_ELEMENTS", 3 * g)  # several candidate masks per sample
    for x, y in zip(knn(queries, points, k, mask, chunk), want):
        assert torch.equal(x, y)


def test_knn_host_syncs_do_not_grow_with_the_blocks(monkeypatch):
    """Every way a tensor reaches the host here (.tolist, .item, nonzero, bool/int/float of a tensor) is
    counted: 2 blocks and 64 blocks of queries cost the same few."""
    calls = []
    for name in ("tolist", "item", "nonzero", "__bool__", "__int__", "__float__", "__index__"):
        original = getattr(torch.Tensor, name)

        def counted(self, *args, _original=original, **kwargs):
            calls.append(1)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)

    def syncs(q):
        queries, points, mask = scene(1, q, 3000, seed=1)
        calls.clear()
        knn(queries, points, 8, mask, chunk=32)
        return len(calls)

    few, many = syncs(64), syncs(64 * 32)
    assert few == many and many <= 5, (few, many)


# -- pinned batches, non_blocking copies, cudnn.benchmark -----------------------------------------------------------


def test_batches_are_pinned_on_cuda_only():
    from sqs.train.loop import batch_loader
    from sqs.train.step_batches import StepBatches

    class Samples(list):
        def collate(self, items):
            return items

    samples, sampler = Samples(range(4)), StepBatches(4, 0, 1, 2, 0, 0)
    assert batch_loader(samples, sampler, 0, torch.device("cuda")).pin_memory
    assert batch_loader(samples, sampler, 0, torch.device("cuda", 1)).pin_memory
    assert not batch_loader(samples, sampler, 0, torch.device("cpu")).pin_memory
    assert not batch_loader(samples, sampler, 0, "cpu").pin_memory


def test_pinning_reaches_the_exported_queries(monkeypatch):
    """A DataLoader's pin_memory pins what it knows (tensors, dicts, lists) and objects with a pin_memory
    method: the PretrainedQueries of a batch are pinned too (Tensor.pin_memory faked: no CUDA here)."""
    from torch.utils.data._utils.pin_memory import pin_memory

    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self, *a: pinned.append(self) or self)
    queries = pretrained((-40.0, -40.0, -5.0, 40.0, 40.0, 3.0), g=4)
    batch = {"images": torch.zeros(1, 2), "targets": [{"boxes": torch.zeros(2, 10)}], "pretrained": queries,
             "tokens": ["t"]}  # fmt: skip
    out = pin_memory(batch)
    assert isinstance(out["pretrained"], PretrainedQueries) and len(pinned) == 2 + 4


def test_every_copy_to_the_device_is_non_blocking(monkeypatch):
    from sqs.train.finetune_detection import DETECTION
    from sqs.train.pretrain import RECONSTRUCTION

    copies = []
    original = torch.Tensor.to

    def to(self, *args, **kwargs):
        copies.append(kwargs.get("non_blocking", False))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", to)
    queries = pretrained((-40.0, -40.0, -5.0, 40.0, 40.0, 3.0), g=4)
    batch = {"images": torch.zeros(1, 2, 8, 8, 3, dtype=torch.uint8), "intrinsics": torch.zeros(1, 2, 3, 3),
             "cam2lidar": torch.zeros(1, 2, 4, 4), "time_diff": torch.zeros(1, 1), "pretrained": queries,
             "targets": [{"labels": torch.zeros(2, dtype=torch.long), "boxes": torch.zeros(2, 10)}],
             "tokens": ["t"]}  # fmt: skip
    for head in (DETECTION, RECONSTRUCTION):  # the detection head's own to_device, and the loop's default
        copies.clear()
        head.to_device(batch, torch.device("cpu"))
        assert len(copies) >= 8 and all(copies), (head.name, copies)


def test_cudnn_benchmark_on_cuda_only():
    from sqs.train.worker_env import use_device

    before = torch.backends.cudnn.benchmark
    try:
        torch.backends.cudnn.benchmark = False
        assert use_device("cpu") == torch.device("cpu") and not torch.backends.cudnn.benchmark
        assert use_device(torch.device("cuda", 0)) == torch.device("cuda", 0)
        assert torch.backends.cudnn.benchmark
    finally:
        torch.backends.cudnn.benchmark = before
