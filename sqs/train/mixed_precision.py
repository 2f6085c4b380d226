"""Mixed precision for the training loop: autocast around the forward and the loss, a loss scaler for float16.

    amp = MixedPrecision(cfg.precision, device)
    with amp.autocast():
        terms, output = step_fn(model, batch)
    amp.backward(terms["loss"]); amp.unscale(optimizer)      # gradients in true units, for clipping and logging
    grad_norm = clip_gradients(...)
    if amp.overflowed(grad_norm) or guard.check(...):         # an fp16 overflow is the scaler's, not the guard's
        amp.step(optimizer)                                   # the scaler skips the update on an overflow
    amp.update()

precision: "fp32" (no autocast), "bf16" (autocast to bfloat16, no scaler: bfloat16 has float32's range) or "fp16"
(autocast to float16 with torch's dynamic loss scaler, starting at `loss_scale`; SparseBEV's
Fp16OptimizerHook starts at 512). Both mixed modes apply on CUDA only: on CPU the loop trains in float32 whatever
the recipe says, because CPU autocast is slower than float32 there (`allow_cpu` is for tests). The modules that
need full precision (camera geometry, the renderer, the splatting, the kNN) keep float32 inside autocast
themselves (sqs/model/precision.py).
"""

from __future__ import annotations

import contextlib
import math

import torch
from torch import Tensor

PRECISIONS = ("fp32", "bf16", "fp16")
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


class MixedPrecision:
    def __init__(self, precision: str, device: torch.device, loss_scale: float = 512.0, allow_cpu: bool = False):
        if precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {PRECISIONS}, got {precision!r}")
        device = torch.device(device)
        self.enabled = precision != "fp32" and (device.type == "cuda" or allow_cpu)
        self.device_type = device.type
        self.dtype = DTYPES.get(precision) if self.enabled else None
        scaled = self.enabled and precision == "fp16"
        self.scaler = torch.amp.GradScaler(device.type, init_scale=loss_scale) if scaled else None

    def autocast(self):
        if not self.enabled:
            return contextlib.nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def backward(self, loss: Tensor) -> None:
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def unscale(self, optimizer: torch.optim.Optimizer) -> None:
        if self.scaler is not None:
            self.scaler.unscale_(optimizer)

    def overflowed(self, grad_norm: Tensor) -> bool:
        """A non-finite gradient norm under the fp16 scaler: the scale was too high this step; the scaler skips
        the update and lowers it, so the step is not a data problem for the non-finite guard."""
        return self.scaler is not None and not math.isfinite(float(grad_norm))

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        if self.scaler is not None:
            self.scaler.step(optimizer)
        else:
            optimizer.step()

    def update(self) -> None:
        if self.scaler is not None:
            self.scaler.update()

    @property
    def loss_scale(self) -> float | None:
        return None if self.scaler is None else float(self.scaler.get_scale())
