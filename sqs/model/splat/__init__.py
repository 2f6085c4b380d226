"""Differentiable Gaussian splatting (RGB + depth + alpha) into pinhole cameras.

`render(...)` is the one entry; see its docstring for shapes, units and rules. Backends: a tiled pure-PyTorch
reference (torch_backend.py), gsplat on CUDA (gsplat_backend.py) and a brute-force one for tests (dense.py).
"""

from .render import RenderOutput, render

__all__ = ["RenderOutput", "render"]
