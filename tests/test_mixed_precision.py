"""The training loop's mixed precision: off on CPU, and where it applies, an fp16 overflow is the scaler's to
handle (the update skipped, the scale lowered), not a non-finite step."""

import torch

from sqs.train.mixed_precision import MixedPrecision


def test_cpu_trains_in_float32_whatever_the_recipe_says():
    for precision in ("fp32", "bf16", "fp16"):
        amp = MixedPrecision(precision, torch.device("cpu"))
        assert not amp.enabled and amp.scaler is None and amp.loss_scale is None
        with amp.autocast():
            assert torch.nn.Linear(4, 4)(torch.ones(1, 4)).dtype == torch.float32


def test_an_fp16_overflow_skips_the_update_lowers_the_scale_and_training_goes_on():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    amp = MixedPrecision("fp16", torch.device("cpu"), loss_scale=2.0**40, allow_cpu=True)  # far too high at first
    x, y = torch.randn(64, 8), torch.randn(64, 1)
    losses, overflows = [], 0
    for _ in range(60):
        before = [p.detach().clone() for p in model.parameters()]
        with amp.autocast():
            out = model(x)
            assert out.dtype == torch.float16
            loss = ((out.float() - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        amp.backward(loss)
        amp.unscale(opt)
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        overflowed = amp.overflowed(norm)
        amp.step(opt)
        amp.update()
        if overflowed:
            overflows += 1
            assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))  # no update at all
        losses.append(loss.item())
    assert overflows >= 1 and amp.loss_scale < 2.0**40
    assert losses[-1] < 0.8 * losses[overflows]  # trains once the scale fits


def test_bf16_needs_no_scaler():
    amp = MixedPrecision("bf16", torch.device("cpu"), allow_cpu=True)
    assert amp.scaler is None
    with amp.autocast():
        assert torch.nn.Linear(4, 4)(torch.ones(1, 4)).dtype == torch.bfloat16
