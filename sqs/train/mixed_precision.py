"""Mixed precision for the training loop: autocast of the forward and loss (or of the image encoder alone), and a
loss scaler for float16.

    amp = MixedPrecision(cfg.precision, device, scope=cfg.autocast_scope, loss_scale=cfg.loss_scale)
    model = amp.prepare(model)                                # scope "encoder": its encode_images autocast
    with amp.autocast():                                      # scope "model": forward and loss autocast
        terms, output = step_fn(model, batch)
    amp.backward(terms["loss"]); amp.unscale(optimizer)      # gradients in true units, for clipping and logging
    grad_norm = clip_gradients(...)
    if amp.overflowed(step, terms, grad_norm) or guard.check(...):  # an fp16 overflow is the scaler's
        amp.step(optimizer)                                   # the scaler skips the update on an overflow
    amp.update()

precision: "fp32" (no autocast), "bf16" (autocast to bfloat16, no scaler: bfloat16 has float32's range; refused
on a GPU without bfloat16, `torch.cuda.is_bf16_supported()`) or "fp16" (autocast to float16 with a loss scaler).
Both mixed modes apply on CUDA only: on CPU the loop trains in float32 whatever the recipe says, because CPU
autocast is slower than float32 there (`allow_cpu` is for tests). The modules that need full precision (camera
geometry, the renderer, the splatting, the kNN, the deformable convolution's sampling positions) keep float32
inside autocast themselves (sqs/model/precision.py).

scope: "model" autocasts the whole forward and the loss. "encoder" is mmcv's fp16 as SparseBEV runs it
(`@auto_fp16(apply_to=("img",), out_fp32=True)` on `extract_img_feat`, the head with `fp16_enabled=False`): only
the image encoder (ImageNet normalisation, ResNet, FPN: `ImageEncoder.encode_images`) runs under autocast, its
feature maps are handed on in float32, and everything after it (sampling, decoder, heads, loss) is float32.

loss_scale (fp16 only): "static" keeps the scale at LOSS_SCALE = 512 for the whole run, mmcv's
`Fp16OptimizerHook(loss_scale=512.)` (GradScaler.update(new_scale=512) every step: an overflowing step is
skipped and the scale stays); "dynamic" is torch's GradScaler starting at 512 (halved on an overflow, doubled
after 2000 clean steps).

Overflows. Under fp16 a non-finite gradient norm is the scaler's (an overflow: the update skipped, a dynamic
scale lowered) only while every loss term is finite. A non-finite loss term is a data or model problem, not a
scale that is too high: `overflowed` says False, the loop's non-finite guard fails the step by name (or skips it
as skip_nonfinite allows) and the scale is left as it was. More than `max_overflows` overflows in a row raise
LossScaleError: the gradients overflow float16 at any scale the scaler reached.
"""

from __future__ import annotations

import contextlib
import functools
import math

import torch
import torch.distributed as dist
from torch import Tensor, nn

PRECISIONS = ("fp32", "bf16", "fp16")
SCOPES = ("model", "encoder")
LOSS_SCALES = ("dynamic", "static")
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
LOSS_SCALE = 512.0  # SparseBEV's Fp16OptimizerHook(loss_scale=512.), and the dynamic scaler's start
MAX_OVERFLOWS = 25  # consecutive overflowing steps before LossScaleError (a dynamic scale is then 512 / 2^25)


class LossScaleError(FloatingPointError):
    """Too many fp16 steps in a row overflowed with finite loss terms."""


class MixedPrecision:
    def __init__(self, precision: str, device: torch.device, loss_scale: str = "dynamic", scope: str = "model",
                 allow_cpu: bool = False, max_overflows: int = MAX_OVERFLOWS, world_size: int = 1,
                 init_scale: float = LOSS_SCALE):  # fmt: skip
        if precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
        if scope not in SCOPES:
            raise ValueError(f"autocast_scope: expected one of {SCOPES}, got {scope!r}")
        if loss_scale not in LOSS_SCALES:
            raise ValueError(f"loss_scale: expected one of {LOSS_SCALES}, got {loss_scale!r}")
        device = torch.device(device)
        self.enabled = precision != "fp32" and (device.type == "cuda" or allow_cpu)
        if self.enabled and precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
            name = torch.cuda.get_device_name(device) if torch.cuda.is_available() else "this CUDA device"
            raise ValueError(f"precision bf16: {name} has no bfloat16 support (torch.cuda.is_bf16_supported() is "
                             "False); train with precision = \"fp16\" or \"fp32\"")
        self.precision, self.scope, self.static = precision, scope, loss_scale == "static"
        self.device, self.device_type = device, device.type
        self.dtype = DTYPES.get(precision) if self.enabled else None
        self.init_scale, self.max_overflows, self.world_size = float(init_scale), max_overflows, world_size
        scaled = self.enabled and precision == "fp16"
        self.scaler = torch.amp.GradScaler(device.type, init_scale=init_scale) if scaled else None
        self.overflows = 0  # consecutive overflowing steps
        self._keep_scale = False

    def prepare(self, model: nn.Module) -> nn.Module:
        """With scope "encoder": every image encoder in `model` (sqs.model.image_encoder.ImageEncoder) runs its
        `encode_images` under autocast and returns float32 feature maps. Returns `model` (changed in place)."""
        if not self.enabled or self.scope == "model":
            return model
        from sqs.model.image_encoder import ImageEncoder  # noqa: PLC0415 (model floor, only where asked)

        encoders = [m for m in model.modules() if isinstance(m, ImageEncoder)]
        if not encoders:
            raise ValueError(f"autocast_scope = \"encoder\": {type(model).__name__} holds no image encoder "
                             "(sqs.model.image_encoder.ImageEncoder)")  # fmt: skip
        for encoder in encoders:
            if not getattr(encoder.encode_images, "sqs_autocast", False):
                encoder.encode_images = self._encoder_autocast(encoder.encode_images)
        return model

    def _encoder_autocast(self, encode_images):
        @functools.wraps(encode_images)
        def run(images: Tensor) -> list[Tensor]:
            with torch.autocast(self.device_type, dtype=self.dtype):
                levels = encode_images(images)
            return [level.float() for level in levels]  # mmcv's out_fp32=True

        run.sqs_autocast = True
        return run

    def autocast(self):
        """The context of the forward and the loss: autocast with scope "model", nothing with "encoder"."""
        if not self.enabled or self.scope == "encoder":
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def backward(self, loss: Tensor) -> None:
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def unscale(self, optimizer: torch.optim.Optimizer) -> None:
        if self.scaler is not None:
            self.scaler.unscale_(optimizer)

    def overflowed(self, step: int, terms: dict, grad_norm: Tensor) -> bool:
        """Whether this step is an fp16 overflow: a non-finite gradient norm under the scaler with every loss term
        finite (on every rank). The scaler then skips the update, so the step is not the non-finite guard's.
        A non-finite term makes it False (the guard's to report) and keeps the scale where it was. Raises
        LossScaleError after more than `max_overflows` overflows in a row. step: completed updates before this
        one (reported 1-based); terms: name -> scalar tensor or None."""
        self._keep_scale = False
        if self.scaler is None or math.isfinite(float(grad_norm)):
            self.overflows = 0
            return False
        # The gradient norm is the same on every rank (DDP averaged the gradients), so every rank gets here.
        named = {k: v for k, v in terms.items() if v is not None}
        bad = [k for k, v in named.items() if not bool(torch.isfinite(v.detach()).all())]
        flag = torch.tensor([int(bool(bad))], dtype=torch.int32, device=self.device)
        if self.world_size > 1:
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if int(flag.item()):
            self._keep_scale = True  # a NaN forward says nothing about the scale
            self.overflows = 0
            return False
        self.overflows += 1
        if self.overflows > self.max_overflows:
            kind = "static" if self.static else "dynamic"
            raise LossScaleError(f"fp16: step {step + 1}: {self.overflows} steps in a row had non-finite gradients "
                                 f"with finite loss terms ({kind} loss scale now {self.loss_scale:g}): the "
                                 "gradients overflow float16 at any scale tried; train with precision = \"bf16\" "
                                 "or \"fp32\", or look for the layer whose gradient is infinite")  # fmt: skip
        return True

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        if self.scaler is not None:
            self.scaler.step(optimizer)
        else:
            optimizer.step()

    def update(self) -> None:
        if self.scaler is None:
            return
        if self.static:
            self.scaler.update(self.init_scale)
        elif self._keep_scale:
            self.scaler.update(self.scaler.get_scale())
        else:
            self.scaler.update()

    @property
    def loss_scale(self) -> float | None:
        return None if self.scaler is None else float(self.scaler.get_scale())
