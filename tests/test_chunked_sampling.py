"""Chunked deformable sampling (sqs/model/deformable.py `aggregate(..., chunk)`): the same values and gradients
as sampling every Gaussian at once, with the per-chunk samples recomputed in backward instead of kept."""

import torch

from sqs.model.deformable import DeformableAggregation, aggregate
from sqs.model.gaussians import Gaussians


def _inputs(b=1, n=2, c=8, k=10, p=3, levels=((4, 10, 16), (8, 5, 8)), g=2):
    torch.manual_seed(0)
    fmaps = [torch.randn(b, n, c, h, w, dtype=torch.float64, requires_grad=True) for _, h, w in levels]
    uv = (torch.rand(b, n, k, p, 2, dtype=torch.float64) * torch.tensor([64.0, 40.0], dtype=torch.float64))
    weights = torch.rand(b, k, p, n, len(levels), g, dtype=torch.float64)
    return [s for s, _, _ in levels], fmaps, uv.requires_grad_(), weights.requires_grad_()


def _saved_bytes(fn, inputs) -> int:
    """Bytes of the distinct storages other than the inputs' that autograd keeps for backward while `fn()` runs."""
    seen, held = {}, {t.untyped_storage().data_ptr() for t in inputs}

    def pack(t):
        if t.untyped_storage().data_ptr() not in held:
            seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(seen.values())


def test_chunked_aggregate_equals_unchunked_values_and_grads():
    strides, fmaps, uv, weights = _inputs()
    full, full_saved = _saved_bytes(lambda: aggregate(fmaps, strides, uv, weights), [*fmaps, uv, weights])
    upstream = torch.randn_like(full)
    grads = torch.autograd.grad(full, [*fmaps, uv, weights], upstream)
    table = sum(f.numel() * f.element_size() for f in fmaps)  # the channels-last copy of the maps both keep
    for chunk in (3, 4, 9):  # uneven, even, one short of K
        out, saved = _saved_bytes(lambda: aggregate(fmaps, strides, uv, weights, chunk), [*fmaps, uv, weights])
        torch.testing.assert_close(out, full, rtol=1e-12, atol=1e-12)
        for got, want in zip(torch.autograd.grad(out, [*fmaps, uv, weights], upstream), grads):
            torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        assert full_saved > table and saved - table < (full_saved - table) / 4  # samples recomputed, not kept
    with torch.no_grad():  # no autograd: plain chunked sums
        torch.testing.assert_close(aggregate(fmaps, strides, uv, weights, 3), full.detach(), rtol=1e-12, atol=1e-12)


def test_module_with_sampling_chunk_matches_module_without():
    torch.manual_seed(1)
    b, k, d = 1, 11, 8
    plain = DeformableAggregation(d, strides=(4, 8), num_groups=2).double().eval()
    with torch.no_grad():
        plain.weights_fc.weight.normal_(0, 0.5)
    chunked = DeformableAggregation(d, strides=(4, 8), num_groups=2, sampling_chunk=4).double().eval()
    chunked.load_state_dict(plain.state_dict())
    intrinsics = torch.tensor([[30.0, 0, 32], [0, 30, 20], [0, 0, 1]], dtype=torch.float64).repeat(b, 2, 1, 1)
    cam2lidar = torch.eye(4, dtype=torch.float64).repeat(b, 2, 1, 1)
    cam2lidar[:, :, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    means = torch.randn(b, k, 3, dtype=torch.float64) + torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)
    g = Gaussians(means, torch.nn.functional.normalize(torch.randn(b, k, 4, dtype=torch.float64), dim=-1),
                  torch.rand(b, k, 3, dtype=torch.float64) + 0.5, torch.rand(b, k, dtype=torch.float64),
                  torch.rand(b, k, 3, dtype=torch.float64))  # fmt: skip
    queries, embed = torch.randn(b, k, d, dtype=torch.float64), torch.randn(b, k, d, dtype=torch.float64)
    fmaps = [torch.randn(b, 2, d, 10, 16, dtype=torch.float64), torch.randn(b, 2, d, 5, 8, dtype=torch.float64)]
    outs = [m(queries, embed, g, fmaps, intrinsics, cam2lidar, (40, 64)) for m in (plain, chunked)]
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-12, atol=1e-12)
    assert outs[0][:, :, :d].abs().sum() > 0  # the cameras see the Gaussians: the comparison is not of zeros
    for out in outs:
        out.square().sum().backward()
    for (name, p0), p1 in zip(plain.named_parameters(), chunked.parameters()):
        torch.testing.assert_close(p1.grad, p0.grad, rtol=1e-12, atol=1e-12, msg=name)


def test_pretrainer_with_the_memory_savers_has_the_same_loss_and_gradients():
    """grad_checkpoint + sampling_chunk through ModelConfig: one training forward (dropouts on, same seed) and
    backward give the same loss and gradients as the model without them."""
    from dataclasses import replace

    from sqs.model.pretrainer import SQSPretrainer
    from sqs.model.pretrainer_config import PRESETS

    cfg = replace(PRESETS["demo"], backbone_norm="frozen", embed_dims=32, ffn_dims=64, num_gaussians=50)
    torch.manual_seed(0)
    plain = SQSPretrainer(cfg)
    saver = SQSPretrainer(replace(cfg, grad_checkpoint=True, sampling_chunk=16))
    saver.load_state_dict(plain.state_dict())
    assert saver.decoder.layers[0].deformable.sampling_chunk == 16 and saver.backbone.grad_checkpoint
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (1, 2, 32, 88, 3), dtype=torch.uint8, generator=g)
    intrinsics = torch.tensor([[40.0, 0, 44], [0, 40, 16], [0, 0, 1]]).repeat(1, 2, 1, 1)
    cam2lidar = torch.eye(4).repeat(1, 2, 1, 1)
    cam2lidar[:, :, :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    losses = []
    for model in (plain, saver):
        torch.manual_seed(2)
        out = model.train()(images, intrinsics, cam2lidar)
        loss = out.queries.square().mean() + out.gaussians.means.square().mean()
        loss.backward()
        losses.append(loss.detach())
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-6, atol=0)
    for (name, p0), p1 in zip(plain.named_parameters(), saver.parameters()):
        if p0.grad is None:
            assert p1.grad is None, name
            continue
        torch.testing.assert_close(p1.grad, p0.grad, rtol=1e-4, atol=1e-6, msg=name)
    assert plain.backbone.conv1.weight.grad.abs().sum() > 0  # the checkpointed backbone got its gradients
