"""The training loop's mixed precision (sqs/train/mixed_precision.py): off on CPU; where it applies, an fp16
overflow is the scaler's to handle (the update skipped, a dynamic scale lowered, a static one kept at 512), a NaN
forward is the non-finite guard's (failed by name, the scale untouched), a run of overflows is an error; bf16 is
refused where the GPU lacks it; mmcv's encoder-only autocast runs only the image encoder in half precision; the
frozen BatchNorm keeps half-precision activations in their dtype."""

import math
from dataclasses import replace

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from cuda_kernels import CudaKernels
from sqs.model.backbone import FrozenBatchNorm2d
from sqs.model.box_coder import encode_boxes
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS as DETECTOR_PRESETS
from sqs.train.detection_loss import DetectionLoss
from sqs.train.mixed_precision import LOSS_SCALE, LossScaleError, MixedPrecision
from sqs.train.nonfinite import NonFiniteError, NonFiniteGuard

HALF = (torch.float16, torch.bfloat16)


def test_cpu_trains_in_float32_whatever_the_recipe_says():
    for precision in ("fp32", "bf16", "fp16"):
        for scope in ("model", "encoder"):
            amp = MixedPrecision(precision, torch.device("cpu"), scope=scope)
            assert not amp.enabled and amp.scaler is None and amp.loss_scale is None
            model = torch.nn.Linear(4, 4)
            assert amp.prepare(model) is model
            with amp.autocast():
                assert model(torch.ones(1, 4)).dtype == torch.float32


def test_unknown_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="precision"):
        MixedPrecision("fp8", torch.device("cpu"))
    with pytest.raises(ValueError, match="autocast_scope"):
        MixedPrecision("fp16", torch.device("cpu"), scope="head")
    with pytest.raises(ValueError, match="loss_scale"):
        MixedPrecision("fp16", torch.device("cpu"), loss_scale="512")


def test_an_fp16_overflow_skips_the_update_lowers_the_scale_and_training_goes_on():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    amp = MixedPrecision("fp16", torch.device("cpu"), init_scale=2.0**40, allow_cpu=True)  # far too high at first
    x, y = torch.randn(64, 8), torch.randn(64, 1)
    losses, overflows = [], 0
    for step in range(60):
        before = [p.detach().clone() for p in model.parameters()]
        with amp.autocast():
            out = model(x)
            assert out.dtype == torch.float16
            loss = ((out.float() - y) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        amp.backward(loss)
        amp.unscale(opt)
        norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        overflowed = amp.overflowed(step, {"loss": loss}, norm)
        amp.step(opt)
        amp.update()
        if overflowed:
            overflows += 1
            assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))  # no update at all
        losses.append(loss.item())
    assert overflows >= 1 and amp.loss_scale < 2.0**40
    assert losses[-1] < 0.8 * losses[overflows]  # trains once the scale fits


def _step(amp, model, opt, step, poison=None, nan_term=False):
    """One loop step with hand-made trouble: `poison` puts an infinity into the first weight's gradient after
    backward (an overflow with finite terms); `nan_term` makes the forward's loss NaN. Returns what the loop's
    decision was: "overflow", "stepped", or the guard's NonFiniteError."""
    with amp.autocast():
        loss = model(torch.ones(4, 3)).float().square().mean()
    if nan_term:
        loss = loss * float("nan")
    opt.zero_grad(set_to_none=True)
    amp.backward(loss)
    if poison is not None:
        next(model.parameters()).grad.view(-1)[0] = poison
    amp.unscale(opt)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
    guard = NonFiniteGuard("finetune_detection", 0)
    try:
        if amp.overflowed(step, {"loss": loss, "loss_cls": loss.detach()}, norm):
            amp.step(opt)
            return "overflow"
        if guard.check(step, {"loss": loss}, norm, ["token-a"]):
            amp.step(opt)
            return "stepped"
    except NonFiniteError as e:
        return e
    finally:
        amp.update()


@pytest.mark.parametrize("mode", ["static", "dynamic"])
def test_the_static_scale_stays_at_512_and_the_dynamic_one_halves(mode):
    torch.manual_seed(1)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    amp = MixedPrecision("fp16", torch.device("cpu"), loss_scale=mode, allow_cpu=True)
    assert amp.loss_scale == LOSS_SCALE == 512.0
    before = [p.detach().clone() for p in model.parameters()]
    assert _step(amp, model, opt, 0, poison=float("inf")) == "overflow"
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))  # skipped
    assert amp.loss_scale == (512.0 if mode == "static" else 256.0)
    assert _step(amp, model, opt, 1) == "stepped"
    assert not all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert amp.loss_scale == (512.0 if mode == "static" else 256.0)  # no growth before 2000 clean steps


def test_a_nan_forward_under_fp16_fails_by_name_and_leaves_the_scale():
    torch.manual_seed(2)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    amp = MixedPrecision("fp16", torch.device("cpu"), loss_scale="dynamic", allow_cpu=True)
    error = _step(amp, model, opt, 6, nan_term=True)
    assert isinstance(error, NonFiniteError)
    assert "step 7" in str(error) and "loss = nan" in str(error) and "token-a" in str(error)
    assert amp.loss_scale == 512.0 and amp.overflows == 0  # not taken for an overflow
    assert _step(amp, model, opt, 7) == "stepped"  # the scaler's state was reset: the next step runs


def test_overflows_in_a_row_are_capped_with_an_error():
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    amp = MixedPrecision("fp16", torch.device("cpu"), loss_scale="static", allow_cpu=True, max_overflows=3)
    assert _step(amp, model, opt, 0, poison=float("inf")) == "overflow"
    assert _step(amp, model, opt, 1) == "stepped" and amp.overflows == 0  # a clean step resets the count
    for step in range(2, 5):
        assert _step(amp, model, opt, step, poison=float("nan")) == "overflow"
    with pytest.raises(LossScaleError, match=r"step 6: 4 steps in a row .* \(static loss scale now 512\)"):
        _step(amp, model, opt, 5, poison=float("inf"))


def test_bf16_is_refused_on_a_gpu_without_it(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    with pytest.raises(ValueError, match=r"bf16: .* no bfloat16 support"):
        MixedPrecision("bf16", torch.device("cuda"))
    MixedPrecision("fp16", torch.device("cuda"))  # fp16 needs no bfloat16
    MixedPrecision("bf16", torch.device("cpu"), allow_cpu=True)  # CPU autocast has bfloat16
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    assert MixedPrecision("bf16", torch.device("cuda")).dtype == torch.bfloat16


def test_bf16_needs_no_scaler():
    amp = MixedPrecision("bf16", torch.device("cpu"), allow_cpu=True)
    assert amp.scaler is None
    with amp.autocast():
        assert torch.nn.Linear(4, 4)(torch.ones(1, 4)).dtype == torch.bfloat16


@pytest.mark.parametrize("dtype", HALF, ids=["fp16", "bf16"])
def test_frozen_batchnorm_keeps_half_activations_half(dtype):
    bn = FrozenBatchNorm2d(4)
    with torch.no_grad():
        bn.weight.copy_(torch.tensor([1.0, 2.0, 0.5, 1.5]))
        bn.running_var.copy_(torch.tensor([1.0, 4.0, 0.25, 2.0]))
        bn.running_mean.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0]))
    x = torch.randn(2, 4, 3, 3)
    out = bn(x.to(dtype))
    assert out.dtype == dtype
    torch.testing.assert_close(out.float(), bn(x), rtol=2e-2, atol=2e-2)
    assert bn(x.double()).dtype == torch.float64


class DtypeRecorder(TorchDispatchMode):
    """Every op's name and its floating output dtypes, with whether the image encoder was running."""

    def __init__(self):
        super().__init__()
        self.in_encoder, self.backward = False, False
        self.ops: list[tuple[str, bool, set, bool]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        dtypes = {t.dtype for t in tree_flatten(out)[0] if isinstance(t, torch.Tensor) and t.is_floating_point()}
        self.ops.append((func.overloadpacket.__name__, self.in_encoder, dtypes, self.backward))
        return out


def _tiny_detector_step(amp):
    torch.manual_seed(0)
    cfg = replace(DETECTOR_PRESETS["tiny"], backbone_norm="frozen")
    model = SparseBEVDetector(cfg).train()
    model = amp.prepare(model)
    h, w = 32, 88
    images = torch.randint(0, 256, (1, 3, h, w, 3), dtype=torch.uint8)
    f = 30.0
    intrinsics = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]).repeat(1, 3, 1, 1)
    cam2lidar = torch.eye(4).repeat(1, 3, 1, 1)
    for i in range(3):
        a = 2 * math.pi * i / 3
        yaw = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        cam2lidar[0, i, :3, :3] = yaw @ torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    boxes = encode_boxes(torch.tensor([[10.0, 2, 0]]), torch.tensor([[2.0, 4.5, 1.6]]), torch.tensor([0.3]),
                         torch.tensor([[1.0, 0]]))  # fmt: skip
    targets = [{"labels": torch.tensor([0]), "boxes": boxes}]
    recorder = DtypeRecorder()

    encode_images = model.encode_images  # as prepared: under autocast or not

    def flagged(images):
        recorder.in_encoder = True
        try:
            return encode_images(images)
        finally:
            recorder.in_encoder = False

    model.encode_images = flagged
    with CudaKernels(), recorder:
        with amp.autocast():
            terms = DetectionLoss(cfg.num_classes)(model(images, intrinsics, cam2lidar, targets), targets)
        recorder.backward = True
        amp.backward(terms["loss"])
    return model, terms, recorder


def test_encoder_only_fp16_runs_the_encoder_in_half_and_everything_after_it_in_float32():
    amp = MixedPrecision("fp16", torch.device("cpu"), scope="encoder", loss_scale="static", allow_cpu=True)
    model, terms, recorder = _tiny_detector_step(amp)
    forward = [op[:3] for op in recorder.ops if not op[3]]
    encoder_convs = [d for name, inside, d in forward if inside and name == "convolution"]
    assert encoder_convs and all(d == {torch.float16} for d in encoder_convs)
    after = [(name, d) for name, inside, d in forward if not inside and d & set(HALF)]
    assert not after, after[:5]  # sampling, decoder, heads and loss: float32 (only the fp32 casts back are half-in)
    assert terms["loss"].dtype == torch.float32 and torch.isfinite(terms["loss"])
    assert amp.loss_scale == 512.0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for n, p in model.named_parameters() if n.startswith("backbone.")
               for g in [p.grad] if g is not None)  # fmt: skip


def test_whole_model_fp16_also_runs_the_head_in_half():
    """The contrast that keeps the check above honest: with scope "model" ops after the encoder do run in half."""
    amp = MixedPrecision("fp16", torch.device("cpu"), scope="model", allow_cpu=True)
    _, _, recorder = _tiny_detector_step(amp)
    assert any(not inside and d & set(HALF) for _, inside, d, backward in recorder.ops if not backward)
