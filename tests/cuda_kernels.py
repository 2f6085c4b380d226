"""A dispatch mode that fails on the ops CUDA has no kernel for at their dtypes, so CPU tests catch them.

CPU has integer matrix products, integer bilinear resizes and half-precision matrix inverses; CUDA does not
(`"addmv_impl_cuda" not implemented for 'Long'`, `linalg.inv: Low precision dtypes not supported`). Run a
model's forward and backward on CPU inside `CudaKernels()` and every such op raises `MissingCudaKernel`,
naming the op and its input dtypes; `seen` keeps every op the run dispatched, so a test can check that the
run reached the paths it meant to cover.
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

aten = torch.ops.aten

# Matrix products: CUDA's kernels (cuBLAS) take floating and complex dtypes only.
MATMULS = {aten.mm, aten.mv, aten.bmm, aten.addmm, aten.addmv, aten.addbmm, aten.baddbmm, aten.dot, aten.vdot,
           aten.matmul, aten.addr, aten.tensordot, aten.einsum, aten.chain_matmul, aten.linalg_multi_dot}  # fmt: skip
# Resizes whose CUDA kernels take floating dtypes only (CPU also takes uint8).
RESIZES = {aten.upsample_bilinear2d, aten._upsample_bilinear2d_aa, aten.upsample_bicubic2d,
           aten._upsample_bicubic2d_aa, aten.upsample_trilinear3d, aten.upsample_linear1d}  # fmt: skip
# Matrix decompositions and solves: cuSOLVER / MAGMA take float32, float64 and complex only (no half, no bf16).
DECOMPOSITION_WORDS = ("inv", "solve", "lu", "cholesky", "eig", "svd", "qr", "det", "lstsq", "pinv", "householder",
                       "triangular")  # fmt: skip
FULL_PRECISION = {torch.float32, torch.float64, torch.complex64, torch.complex128}


class MissingCudaKernel(RuntimeError):
    """An op that would fail on CUDA for its input dtypes."""


def _is_decomposition(name: str) -> bool:
    return name.startswith(("linalg_", "_linalg_", "cholesky", "triangular_solve", "lu_", "_lu_")) and any(
        w in name for w in DECOMPOSITION_WORDS
    )


class CudaKernels(TorchDispatchMode):
    """Raise MissingCudaKernel on an op that CUDA cannot run for its input dtypes (see the module docstring)."""

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        packet = func.overloadpacket
        name = packet.__name__
        self.seen.add(name)
        dtypes = [t.dtype for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor)]
        if packet in MATMULS and any(not (d.is_floating_point or d.is_complex) for d in dtypes):
            raise MissingCudaKernel(f"aten.{name} on {dtypes}: CUDA has no integer matrix product")
        if packet in RESIZES and any(not d.is_floating_point for d in dtypes):
            raise MissingCudaKernel(f"aten.{name} on {dtypes}: CUDA resizes floating-point tensors only")
        if _is_decomposition(name) and any(d not in FULL_PRECISION for d in dtypes if d != torch.int32):
            raise MissingCudaKernel(f"aten.{name} on {dtypes}: CUDA decomposes float32/float64 matrices only")
        return func(*args, **kwargs)
