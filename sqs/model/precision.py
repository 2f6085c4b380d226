"""Full-precision regions: what must not run in float16 / bfloat16, whatever the autocast state.

Under `torch.autocast` matrix products run in half precision. That is right for features and wrong for
- geometry: poses, intrinsics, their inverses and projections (a 50 m coordinate has a 3 cm step in float16, a
  25 cm step in bfloat16; CUDA has no half-precision `linalg.inv` and CUDA autocast does not promote it);
- the custom kernels (the tiled renderer, the occupancy splatting), which accumulate into float32 buffers and
  recompute their forward in backward: both passes must see one precision;
- distances ranked by the exact kNN (float16 keeps the exact 16 neighbours for about 3 in 4 queries).

`full_precision` marks such a function: its floating-point tensor arguments below float32 are cast to float32
(float64 stays float64), and it runs with autocast disabled on its tensors' device and with float32 matrix
products in full precision (`torch.set_float32_matmul_precision("highest")`: no TF32 on CUDA, no bfloat16
passes on CPU), the caller's setting restored after. On the forward and backward of a `torch.autograd.Function`
it does what `torch.amp.custom_fwd(cast_inputs=torch.float32)` / `custom_bwd` do, for any device type and
without demoting float64.
"""

from __future__ import annotations

import contextlib
import functools

import torch
from torch import Tensor


def at_least_float32(x: Tensor) -> Tensor:
    """x as float32 if it is a float16 / bfloat16 tensor; otherwise x itself (float64, integers, bools)."""
    if x.is_floating_point() and x.dtype not in (torch.float32, torch.float64):
        return x.float()
    return x


def full_precision_dtype(*tensors: Tensor) -> torch.dtype:
    """The common floating dtype of `tensors`, at least float32."""
    dtype = torch.float32
    for t in tensors:
        if t.is_floating_point():
            dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def autocast_off(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast disabled on `device`'s type (a no-op on devices without autocast, e.g. `meta`)."""
    if torch.amp.is_autocast_available(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


@contextlib.contextmanager
def highest_matmul_precision():
    """float32 matrix products in full float32 inside (no TF32), the previous setting restored after."""
    saved = torch.get_float32_matmul_precision()
    if saved == "highest":
        yield
        return
    torch.set_float32_matmul_precision("highest")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(saved)


def full_precision(fn):
    """Decorator: run `fn` in full precision (module docstring). Only direct tensor arguments are cast."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, Tensor)]
        if not tensors:
            return fn(*args, **kwargs)
        args = [at_least_float32(a) if isinstance(a, Tensor) else a for a in args]
        kwargs = {k: at_least_float32(v) if isinstance(v, Tensor) else v for k, v in kwargs.items()}
        with autocast_off(tensors[0].device), highest_matmul_precision():
            return fn(*args, **kwargs)

    return wrapper
