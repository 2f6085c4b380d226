"""The image encoder: ResNet with torchvision's names, checkpoint key maps, frozen options, and the FPN."""

import pytest
import torch

from sqs.model.backbone import FrozenBatchNorm2d, ResNet
from sqs.model.backbone_weights import load_backbone
from sqs.model.fpn import FPN

# torchvision's resnet{18,34,50,101}: parameter counts including the 1000-class classifier (its model docs).
TORCHVISION_PARAMS = {18: 11_689_512, 34: 21_797_672, 50: 25_557_032, 101: 44_549_160}
BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}
BN_KEYS = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def torchvision_keys(depth: int) -> list[str]:
    """torchvision's ResNet state-dict keys, written out from its naming rules (not from our model)."""
    bottleneck = depth >= 50
    keys = ["conv1.weight"] + [f"bn1.{k}" for k in BN_KEYS]
    for stage, blocks in enumerate(BLOCKS[depth], start=1):
        for i in range(blocks):
            p = f"layer{stage}.{i}"
            for j in (1, 2, 3) if bottleneck else (1, 2):
                keys += [f"{p}.conv{j}.weight"] + [f"{p}.bn{j}.{k}" for k in BN_KEYS]
            if i == 0 and (stage > 1 or bottleneck):
                keys += [f"{p}.downsample.0.weight"] + [f"{p}.downsample.1.{k}" for k in BN_KEYS]
    return keys + ["fc.weight", "fc.bias"]


@pytest.mark.parametrize("depth", [18, 34, 50, 101])
def test_names_and_sizes_match_torchvision(depth):
    with torch.device("meta"):
        model = ResNet(depth)
    expected = [k for k in torchvision_keys(depth) if not k.startswith("fc.")]
    assert list(model.state_dict()) == expected
    fc = 513_000 if depth < 50 else 2_049_000
    assert sum(p.numel() for p in model.parameters()) == TORCHVISION_PARAMS[depth] - fc
    assert model.out_channels == ((64, 128, 256, 512) if depth < 50 else (256, 512, 1024, 2048))


def _random_state(model: torch.nn.Module) -> dict:
    state = {}
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7)
        elif k.endswith("running_var"):
            state[k] = torch.rand_like(v) + 0.5
        else:
            state[k] = torch.randn_like(v) * 0.1
    return state


def test_torchvision_state_dict_round_trip(tmp_path):
    source = ResNet(18)
    checkpoint = {**_random_state(source), "fc.weight": torch.randn(1000, 512), "fc.bias": torch.randn(1000)}
    torch.save(checkpoint, tmp_path / "r18.pth")
    target = ResNet(18)
    decl = dict(style="pytorch", dcn_stages=(False,) * 4, ignore=("fc.*",))
    report = load_backbone(target, str(tmp_path / "r18.pth"), "torchvision", **decl)
    assert report.ignored == ["fc.weight", "fc.bias"]
    for k, v in target.state_dict().items():
        assert torch.equal(v, checkpoint[k]), k
    # The same checkpoint loads into the frozen-BN variant, which then computes what eval-mode BN does.
    frozen = ResNet(18, norm="frozen")
    report = load_backbone(frozen, str(tmp_path / "r18.pth"), "torchvision", **decl)
    assert len(report.counters_skipped) == 20  # one num_batches_tracked per BatchNorm: not weights
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in frozen.modules())
    x = torch.randn(1, 3, 64, 96)
    target.eval()
    for a, b in zip(target(x), frozen(x)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_caffe_style_moves_the_stride():
    pytorch, caffe = ResNet(50, style="pytorch"), ResNet(50, style="caffe")
    assert pytorch.layer2[0].conv1.stride == (1, 1) and pytorch.layer2[0].conv2.stride == (2, 2)
    assert caffe.layer2[0].conv1.stride == (2, 2) and caffe.layer2[0].conv2.stride == (1, 1)
    outs = caffe(torch.randn(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [(2, 256, 16, 24), (2, 512, 8, 12), (2, 1024, 4, 6), (2, 2048, 2, 3)]


def test_frozen_stages_stop_gradients_and_statistics():
    model = ResNet(18, frozen_stages=2).train()
    frozen = [model.conv1, model.bn1, model.layer1, model.layer2]
    assert all(not p.requires_grad for m in frozen for p in m.parameters())
    assert all(p.requires_grad for m in (model.layer3, model.layer4) for p in m.parameters())
    before_frozen = model.layer2[0].bn1.running_mean.clone()
    before_free = model.layer3[0].bn1.running_mean.clone()
    outs = model(torch.randn(2, 3, 64, 64))
    sum(o.mean() for o in outs).backward()
    assert torch.equal(model.layer2[0].bn1.running_mean, before_frozen)  # eval mode kept
    assert not torch.equal(model.layer3[0].bn1.running_mean, before_free)
    assert model.layer1[0].conv1.weight.grad is None and model.layer3[0].conv1.weight.grad is not None


def test_frozen_batchnorm_ignores_num_batches_tracked():
    bn = torch.nn.BatchNorm2d(4)
    frozen = FrozenBatchNorm2d(4)
    frozen.load_state_dict(bn.state_dict(), strict=True)
    assert "num_batches_tracked" not in frozen.state_dict()


def test_grad_checkpoint_gives_the_same_gradients():
    torch.manual_seed(0)
    plain = ResNet(18)
    ckpt = ResNet(18, grad_checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    x = torch.randn(2, 3, 32, 32)
    for model in (plain, ckpt):
        sum(o.square().mean() for o in model(x)).backward()
    torch.testing.assert_close(plain.layer2[0].conv1.weight.grad, ckpt.layer2[0].conv1.weight.grad)


@pytest.mark.parametrize(
    ("strides", "sizes"),
    [((4, 8, 16, 32), [(16, 22), (8, 11), (4, 6), (2, 3)]), ((8, 16, 32, 64), [(8, 11), (4, 6), (2, 3), (1, 2)])],
)
def test_fpn_levels(strides, sizes):
    backbone = ResNet(18)
    fpn = FPN(backbone.out_channels, 32, strides)
    outs = fpn(backbone(torch.randn(2, 3, 64, 88)))
    assert [tuple(o.shape) for o in outs] == [(2, 32, h, w) for h, w in sizes]
    assert len(fpn.extra_convs) == (1 if strides[-1] == 64 else 0)


def test_fpn_rejects_bad_strides():
    with pytest.raises(ValueError, match="strides"):
        FPN((64, 128, 256, 512), 32, (4, 16, 32, 64))


def _train_step(net: ResNet) -> None:
    net.train()
    torch.manual_seed(1)
    x = torch.randn(2, 3, 32, 32) * 3 + 1  # statistics far from the initial (0, 1), so an update would show
    sum(o.square().mean() for o in net(x)).backward()
    with torch.no_grad():
        for p in net.parameters():
            if p.grad is not None:
                p -= 0.1 * p.grad


def _bn_state(net: ResNet, stage: str) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in net.state_dict().items() if k.startswith(stage) and ".bn" in "." + k}


@pytest.mark.parametrize("norm", ["batch_eval", "batch"])
def test_norm_eval_trains_scale_and_shift_and_keeps_the_running_statistics(norm):
    """SparseBEV's backbone (norm_cfg requires_grad=True, norm_eval=True, frozen_stages=1): after a training step
    the running statistics of every BatchNorm are what they were, the affine parameters of stages 2-4 moved and
    those of the frozen stem and layer1 did not. Plain "batch" (the control) updates its statistics."""
    torch.manual_seed(0)
    net = ResNet(18, norm=norm, frozen_stages=1)
    before = {stage: _bn_state(net, stage) for stage in ("bn1", "layer1", "layer2", "layer4")}
    _train_step(net)
    after = {stage: _bn_state(net, stage) for stage in before}
    assert all(not m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)) == (norm == "batch_eval")
    for stage in before:
        for key, old in before[stage].items():
            new = after[stage][key]
            statistic = key.endswith(("running_mean", "running_var", "num_batches_tracked"))
            frozen = stage in ("bn1", "layer1")
            if statistic:
                assert torch.equal(old, new) == (norm == "batch_eval" or frozen), key
            else:
                assert torch.equal(old, new) == frozen, key
    assert any(p.requires_grad for n, p in net.named_parameters() if n.startswith("layer2") and ".bn" in n)
