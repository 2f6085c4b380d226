"""SparseBEV's box code: a 3D box with velocity as 10 numbers, and the conversions the detector needs.

    code = (x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy)

x, y, z: the box centre (not the bottom), metres, LiDAR frame; w, l, h: width, length, height in metres, in
nuScenes' `size` order; yaw: radians about the LiDAR z axis, 0 = the box's length along +x (its local x is the
length, local y the width); vx, vy: m/s in the LiDAR frame's xy. Log sizes keep sizes positive and make the L1
loss relative; sin/cos make the yaw continuous.

Two forms of the same code appear (SparseBEV `models/bbox/utils.py`):
- the *metric* code above, what the loss and the matcher compare (`encode_boxes` / `decode_boxes`);
- the *query* code the decoder refines, where x, y, z are normalised to [0, 1] over `pc_range`
  (`to_query_code` / `to_metric_code`), so the centre can be refined in logit space and stay inside the range.

Departure: SparseBEV's loss-side code orders the numbers (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy);
this project keeps one order everywhere. Code weights keep their meaning: 2 on x and y, 1 elsewhere.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

CODE_SIZE = 10
XYZ, LOG_SIZE, SIN, COS, VEL = slice(0, 3), slice(3, 6), 6, 7, slice(8, 10)
# SparseBEV's `code_weights`: the centre's x and y count twice in the matching cost and the L1 loss.
CODE_WEIGHTS = (2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)


def encode_boxes(centers: Tensor, sizes: Tensor, yaws: Tensor, velocities: Tensor) -> Tensor:
    """centers (..., 3) m, sizes (..., 3) w/l/h m (> 0), yaws (...) rad, velocities (..., 2) m/s (nan allowed)
    -> metric code (..., 10). A nan velocity stays nan (the loss masks it)."""
    return torch.cat([centers, sizes.log(), yaws.sin()[..., None], yaws.cos()[..., None], velocities], dim=-1)


def decode_boxes(code: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Metric code (..., 10) -> (centers (..., 3) m, sizes (..., 3) w/l/h m, yaws (...) rad in (-pi, pi],
    velocities (..., 2) m/s). sin and cos need not be normalised: the yaw is atan2(sin, cos)."""
    return code[..., XYZ], code[..., LOG_SIZE].exp(), torch.atan2(code[..., SIN], code[..., COS]), code[..., VEL]


def _range(pc_range: Sequence[float], like: Tensor) -> tuple[Tensor, Tensor]:
    lo = like.new_tensor(pc_range[:3])
    return lo, like.new_tensor(pc_range[3:6]) - lo


def to_query_code(code: Tensor, pc_range: Sequence[float]) -> Tensor:
    """Metric code -> query code: x, y, z mapped to (x - min) / (max - min); the rest unchanged."""
    lo, extent = _range(pc_range, code)
    return torch.cat([(code[..., XYZ] - lo) / extent, code[..., 3:]], dim=-1)


def to_metric_code(code: Tensor, pc_range: Sequence[float]) -> Tensor:
    """Query code -> metric code: x, y, z mapped back to metres; the rest unchanged."""
    lo, extent = _range(pc_range, code)
    return torch.cat([code[..., XYZ] * extent + lo, code[..., 3:]], dim=-1)


def grid_query_code(num_queries: int, log_height: float = 1.5) -> Tensor:
    """SparseBEV's initial boxes (`SparseBEVHead._init_layers`), in the query code: (Q, 10).

    Q must be a square g x g: centres at ((i + 0.5) / g, (j + 0.5) / g) over the BEV range, z = 0 (the bottom of
    the range), log h = 1.5 (h = 4.5 m: a pillar that reaches from the ground up through the objects), zero
    velocity; log w, log l, sin, cos are N(0, 1) draws (nn.Embedding's default), as in SparseBEV.
    """
    g = int(round(num_queries**0.5))
    if g * g != num_queries or num_queries < 1:
        raise ValueError(f"num_queries: SparseBEV lays its queries on a square BEV grid, expected a square number "
                         f"(e.g. 900 = 30 x 30), got {num_queries}")  # fmt: skip
    code = torch.randn(num_queries, CODE_SIZE)
    ij = torch.stack(torch.meshgrid(torch.arange(g), torch.arange(g), indexing="ij"), dim=-1).reshape(-1, 2)
    code[:, 0:2] = (ij.float() + 0.5) / g
    code[:, 2] = 0.0
    code[:, 5] = log_height
    code[:, VEL] = 0.0
    return code
