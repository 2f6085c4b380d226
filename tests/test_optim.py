"""The optimiser (sqs/train/optim.py): fused AdamW gives the loop implementation's update, groups keep their LR;
the cosine per epoch as mmcv's by_epoch moves it, and the recipes that use it."""

import math

import pytest
import torch
from torch import nn

from sqs.train.optim import Schedule, build_optimizer, set_lr


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = nn.Linear(5, 4)
        self.head = nn.Sequential(nn.Linear(4, 3), nn.LayerNorm(3))


def test_fused_adamw_takes_the_same_steps_as_the_loop_implementation():
    torch.manual_seed(0)
    fused_net, loop_net = _Net(), _Net()
    loop_net.load_state_dict(fused_net.state_dict())
    fused = build_optimizer(fused_net, 1e-2, weight_decay=0.01, backbone_lr_mult=0.1)
    assert all(group["fused"] for group in fused.param_groups)
    loop = torch.optim.AdamW(
        [{"params": list(loop_net.backbone.parameters()), "lr": 1e-3}, {"params": list(loop_net.head.parameters())}],
        lr=1e-2, weight_decay=0.01, foreach=False)  # fmt: skip
    x = torch.randn(8, 5)
    for step in range(5):
        for net, opt in ((fused_net, fused), (loop_net, loop)):
            if opt is fused:
                set_lr(opt, 1e-2 * (step + 1) / 5)
            else:
                opt.param_groups[0]["lr"], opt.param_groups[1]["lr"] = 1e-3 * (step + 1) / 5, 1e-2 * (step + 1) / 5
            opt.zero_grad()
            net.head(net.backbone(x)).square().sum().backward()
            opt.step()
    for (name, a), b in zip(fused_net.named_parameters(), loop_net.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=2e-6, msg=name)  # float rounding, amplified by Adam
    moved = fused_net.backbone.weight - _Net().backbone.weight  # not all equal to a fresh init's
    assert moved.abs().sum() > 0


def test_the_per_epoch_cosine_moves_once_an_epoch_as_mmcv_s_by_epoch():
    # 4 epochs of 10 steps, 5 warm-up steps from 1e-5 to 1e-3, floor 1e-3 x 1e-3: mmcv's CosineAnnealing with
    # by_epoch=True gives every step of epoch e the cosine at e / 4 (the warm-up steps aside).
    s = Schedule(peak_lr=1e-3, warmup_steps=5, total_steps=40, warmup_init_lr=1e-5, min_lr_ratio=1e-3,
                 steps_per_epoch=10)
    floor = 1e-6
    expected = [floor + 0.5 * (1e-3 - floor) * (1 + math.cos(math.pi * e / 4)) for e in range(4)]
    assert s(2) == pytest.approx(1e-5 + (1e-3 - 1e-5) * 2 / 5)
    assert [s(step) for step in range(5, 10)] == pytest.approx([1e-3] * 5)  # epoch 0 after the warm-up: the peak
    for e in range(1, 4):
        assert {round(s(step), 12) for step in range(10 * e, 10 * e + 10)} == {round(expected[e], 12)}
    assert s(39) > 100 * floor  # the last epoch sits at cos(3/4), far above the floor: mmcv never reaches it
    per_step = Schedule(1e-3, 5, 40, 1e-5, 1e-3)
    assert per_step(39) == pytest.approx(floor) and per_step(12) != per_step(13)


def test_sparsebev_recipes_schedule_by_epoch_and_gaussianformer_s_by_step():
    from sqs.train.finetune_detection_config import PAPER_PRESETS
    from sqs.train.finetune_detection_config import PRESETS as DETECTION
    from sqs.train.finetune_occupancy_config import PRESETS as OCCUPANCY
    from sqs.train.pretrain_config import PRESETS as PRETRAIN

    assert all(DETECTION[name].schedule_by == "epoch" for name in PAPER_PRESETS)
    assert DETECTION["demo"].schedule_by == "step" and OCCUPANCY["paper"].schedule_by == "step"
    assert PRETRAIN["paper"].schedule_by == "step"
    # 1,000 labelled samples at batch 8: 125 steps an epoch; per step: 0 (the cosine moves every step).
    assert DETECTION["paper"].steps_per_epoch(1000) == 125 and OCCUPANCY["paper"].steps_per_epoch(1000) == 0


def test_the_anchor_lr_factor_reaches_the_pretrainer_s_shared_anchors_only():
    from sqs.model.pretrainer import SQSPretrainer
    from sqs.model.pretrainer_config import ModelConfig
    from sqs.train.pretrain_config import PretrainConfig

    assert PretrainConfig(preset="demo").name_mults() == {}  # the paper's: one LR for anchors and network
    cfg = PretrainConfig(preset="demo", anchor_lr_mult=0.1)
    assert cfg.name_mults() == {"anchors": 0.1}
    model = SQSPretrainer(ModelConfig(depth=18, embed_dims=16, num_gaussians=8, sh_degree=None, ffn_dims=32,
                                      image_size=(32, 64)))  # fmt: skip
    opt = build_optimizer(model, 1e-3, name_mults=cfg.name_mults())
    groups = {g["name"]: g for g in opt.param_groups}
    assert [p is model.anchors.anchor for p in groups["anchors"]["params"]] == [True]  # a whole-part match only
    assert groups["anchors"]["lr"] == pytest.approx(1e-4)
    set_lr(opt, 2e-3)
    assert groups["anchors"]["lr"] == pytest.approx(2e-4) and groups["rest"]["lr"] == pytest.approx(2e-3)
