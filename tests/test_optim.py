"""The optimiser (sqs/train/optim.py): fused AdamW gives the loop implementation's update, groups keep their LR."""

import torch
from torch import nn

from sqs.train.optim import build_optimizer, set_lr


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
