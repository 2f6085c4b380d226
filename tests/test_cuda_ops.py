"""Every model's forward and backward dispatches only ops CUDA has kernels for at their dtypes, in float32 and
under CPU autocast (bfloat16, float16), with finite gradients.

No GPU runs these tests: each model runs on CPU (tiny configurations) under tests/cuda_kernels.py's dispatch mode,
which raises on an integer matrix product, an integer bilinear resize or a half-precision matrix decomposition:
the ops whose CPU kernels exist and whose CUDA kernels do not (the occupancy head's `c @ strides` was one).
"""

import math
from dataclasses import replace

import pytest
import torch

from cuda_kernels import CudaKernels, MissingCudaKernel
from sqs.data.resize import network_inputs
from sqs.data.surroundocc import GRID
from sqs.eval.occupancy_metric import OccupancyMetric
from sqs.model.box_coder import encode_boxes
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS as DETECTOR_PRESETS
from sqs.model.interaction import PretrainedQueries, QueryInteraction, gaussian_params, knn
from sqs.model.interaction_config import InteractionConfig
from sqs.model.occupancy_model import OCCUPANCY_PRESETS, OccupancyConfig, OccupancyModel
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS
from sqs.train.detection_loss import DetectionLoss
from sqs.train.occupancy_loss import occupancy_loss
from sqs.train.reconstruction_loss import reconstruction_loss
from sqs.train.reconstruction_loss_config import LossConfig

H, W = 32, 88
OPTICAL_TO_LIDAR = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def ring_cameras(b: int, n: int, height: int = H, width: int = W):
    """n pinhole cameras 1.5 m above the LiDAR origin looking outwards every 360/n degrees."""
    f = 60.0 * width / 176
    intrinsics = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]]).repeat(b, n, 1, 1)
    cam2lidar = torch.eye(4).repeat(b, n, 1, 1)
    for i in range(n):
        a = 2 * math.pi * i / n
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        cam2lidar[:, i, :3, :3] = yaw @ OPTICAL_TO_LIDAR
    cam2lidar[:, :, 2, 3] = 1.5
    return intrinsics, cam2lidar


def pretrained_queries(b: int, g: int = 40, dims: int = 16) -> PretrainedQueries:
    gen = torch.Generator().manual_seed(0)
    means = torch.rand(b, g, 3, generator=gen) * 40 - 20
    mask = torch.ones(b, g, dtype=torch.bool)
    mask[-1, g // 2 :] = False
    return PretrainedQueries(torch.randn(b, g, dims, generator=gen).half(), torch.rand(b, g, 14, generator=gen),
                             means, mask)  # fmt: skip


def autocast(dtype):
    """CPU autocast in `dtype`, or nothing for None (float32)."""
    return torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None)


PRECISIONS = pytest.mark.parametrize("precision", [None, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])


def backward_is_finite(model: torch.nn.Module, loss: torch.Tensor) -> None:
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads)
    assert sum(bool(g.any()) for g in grads) > len(grads) // 2


def test_the_mode_catches_what_cuda_lacks():
    ints = torch.arange(12).view(4, 3)
    with CudaKernels():
        with pytest.raises(MissingCudaKernel, match="integer matrix product"):
            ints @ torch.tensor([3, 2, 1])  # the occupancy head's old `c @ strides`
        with pytest.raises(MissingCudaKernel, match="integer matrix product"):
            torch.einsum("ij,jk->ik", ints, ints.T)
        with pytest.raises(MissingCudaKernel, match="float32/float64"):
            torch.linalg.inv(torch.eye(4, dtype=torch.bfloat16))
        with pytest.raises(MissingCudaKernel, match="resizes"):
            torch.nn.functional.interpolate(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), size=(4, 4), mode="bilinear",
                                            antialias=True)  # fmt: skip
        # What CUDA has: floating products and inverses in float32 / float64, integer elementwise arithmetic.
        torch.linalg.inv(torch.eye(4, dtype=torch.float64)) @ torch.eye(4, dtype=torch.float64)
        (ints * torch.tensor([3, 2, 1])).sum(-1)


@PRECISIONS
def test_pretraining_forward_loss_and_backward(precision):
    torch.manual_seed(0)
    cfg = replace(PRESETS["demo"], depth=18, num_gaussians=96, embed_dims=32, ffn_dims=64, sh_degree=1,
                  pc_range=(-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), scale_range=(0.1, 1.5))  # fmt: skip
    model = SQSPretrainer(cfg).train()
    images = torch.randint(0, 256, (1, 2, H, W, 3), dtype=torch.uint8)
    depth = torch.rand(1, 2, H, W) * 20
    intrinsics, cam2lidar = ring_cameras(1, 2)
    with CudaKernels() as mode:
        with autocast(precision):
            out = model(images, intrinsics, cam2lidar)
            loss = reconstruction_loss(out.gaussians, images, depth, intrinsics, cam2lidar,
                                       LossConfig(render_size=(16, 44), backend="torch"))  # fmt: skip
        backward_is_finite(model, loss.total)
    assert {"convolution", "_embedding_bag", "linalg_inv_ex", "index_add", "bmm"} <= mode.seen


@PRECISIONS
def test_occupancy_training_and_evaluation_with_the_interaction(precision):
    torch.manual_seed(0)
    net = replace(OCCUPANCY_PRESETS["demo"].net, depth=18, num_gaussians=120, embed_dims=32, ffn_dims=64,
                  scale_range=(0.08, 1.0))  # fmt: skip
    interaction = InteractionConfig(enabled=True, k=4, num_heads=4, layers=(1,), gaussian_dims=16, param_dims=14)
    model = OccupancyModel(OccupancyConfig(net=net, interaction=interaction)).train()
    images = torch.randint(0, 256, (1, 2, 2 * H, 2 * W, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = ring_cameras(1, 2, 2 * H, 2 * W)
    labels = torch.zeros(1, *GRID, dtype=torch.uint8)
    labels[0, 90:110, 90:110, 3:5] = 11
    pretrained = pretrained_queries(1)
    with CudaKernels() as mode:
        inputs = network_inputs(images, intrinsics, (H, W))  # resized as training and evaluation do
        with autocast(precision):
            loss = occupancy_loss(model(*inputs, cam2lidar, pretrained).logits, labels)["loss"]
        backward_is_finite(model, loss)
        model.eval()
        with torch.no_grad(), autocast(precision):  # sqs/infer/evaluate_occupancy.py's path
            metric = OccupancyMetric()
            metric.update(model(*inputs, cam2lidar, pretrained).logits.argmax(-1), labels)
    assert metric.compute()["iou"] >= 0
    assert {"_upsample_bilinear2d_aa", "index_add", "topk", "linalg_inv_ex"} <= mode.seen


@pytest.mark.parametrize("interaction, precision", [(False, None), (True, None), (True, torch.bfloat16),
                                                     (True, torch.float16)], ids=["fp32", "sqs-fp32", "sqs-bf16",
                                                                                  "sqs-fp16"])  # fmt: skip
def test_detection_training_and_prediction(interaction, precision):
    torch.manual_seed(0)
    tiny = DETECTOR_PRESETS["tiny"]
    cfg = replace(tiny, interaction=replace(tiny.interaction, enabled=interaction, gaussian_dims=16, param_dims=14,
                                            layers=(1,) if interaction else ()))  # fmt: skip
    model = SparseBEVDetector(cfg).train()
    images = torch.randint(0, 256, (2, 3, H, W, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = ring_cameras(2, 3)
    boxes = encode_boxes(torch.tensor([[10.0, 2, 0], [-5, 8, 1]]), torch.tensor([[2.0, 4.5, 1.6], [3, 11, 3.5]]),
                         torch.tensor([0.3, -1.0]), torch.tensor([[1.0, 0], [0, 0]]))  # fmt: skip
    targets = [{"labels": torch.tensor([0, 3]), "boxes": boxes}, {"labels": torch.tensor([7]), "boxes": boxes[:1]}]
    pretrained = pretrained_queries(2) if interaction else None
    with CudaKernels():
        with autocast(precision):
            loss = DetectionLoss(cfg.num_classes)(model(images, intrinsics, cam2lidar, targets, pretrained), targets)
        backward_is_finite(model, loss["loss"])
        model.eval()
        with torch.no_grad(), autocast(precision):
            dets = model.predict(model(images, intrinsics, cam2lidar, pretrained=pretrained))
    assert len(dets) == 2


@PRECISIONS
def test_temporal_detection_training(precision):
    """Two frames of three cameras: the velocity warp, the per-frame projection and the frame-gap division."""
    torch.manual_seed(0)
    cfg = replace(DETECTOR_PRESETS["tiny"], num_frames=2)
    model = SparseBEVDetector(cfg).train()
    images = torch.randint(0, 256, (1, 6, H, W, 3), dtype=torch.uint8)
    intrinsics, cam2lidar = ring_cameras(1, 3)
    intrinsics, cam2lidar = intrinsics.repeat(1, 2, 1, 1), cam2lidar.repeat(1, 2, 1, 1)
    cam2lidar[:, 3:, 0, 3] = -0.5  # the ego 0.5 m further back in the older frame
    boxes = encode_boxes(torch.tensor([[10.0, 2, 0]]), torch.tensor([[2.0, 4.5, 1.6]]), torch.tensor([0.3]),
                         torch.tensor([[3.0, 0]]))  # fmt: skip
    targets = [{"labels": torch.tensor([0]), "boxes": boxes}]
    with CudaKernels():
        with autocast(precision):
            out = model(images, intrinsics, cam2lidar, targets, time_diff=torch.tensor([[0.0, 0.5]]))
            loss = DetectionLoss(cfg.num_classes)(out, targets)
        backward_is_finite(model, loss["loss"])


def test_the_interaction_and_its_neighbour_search_with_the_brute_force_fallback():
    torch.manual_seed(0)
    b, q, g = 2, 50, 90
    means = torch.rand(b, g, 3) * 20 - 10
    params = gaussian_params(means, torch.rand(b, g, 3), torch.nn.functional.normalize(torch.randn(b, g, 4), dim=-1),
                             torch.rand(b, g), torch.rand(b, g, 3))  # fmt: skip
    module = QueryInteraction(32, 24, k=8, num_heads=4, knn_chunk=8)
    queries = torch.randn(b, q, 32, requires_grad=True)
    far = torch.cat([torch.rand(b, q - 5, 3) * 20 - 10, torch.rand(b, 5, 3) * 400 - 200], 1)  # some fail the test
    with CudaKernels() as mode:
        out = module(queries, far, torch.randn(b, g, 24), params, means, torch.rand(b, g) > 0.1)
        out.square().mean().backward()
        knn(far, means, 8, chunk=8)
    assert queries.grad is not None and torch.isfinite(queries.grad).all()
    assert {"topk", "addmm", "sort"} <= mode.seen
