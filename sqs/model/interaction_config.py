"""The query interaction's configuration, one for every host model (occupancy, detection); no torch here.

The module is sqs/model/interaction.py (`QueryInteractions` builds it from this); the paper is silent on all of
these, so each is a parameter with the default and the reason given there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import BOX, NON_NEGATIVE, POSITIVE, PROBABILITY

DEFAULT_PC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)  # SurroundOcc / GaussianFormer, metres


@dataclass(frozen=True)
class InteractionConfig:
    """enabled: insert it (the `queries` and `sqs` variants; the fine-tuning sets it from the variant).
    k, num_heads, dropout: neighbours, heads and output dropout of each insertion (16, 8, 0).
    layers: the decoder layers (steps) that run it, by index; () = every one.
    shared: one module's weights serve every chosen layer (the detector, whose decoder layers share their
        weights too), else each chosen layer has its own (the occupancy model).
    knn_chunk: task queries per spatial block of the neighbour search.
    gaussian_dims, param_dims, pc_range: width of the exported query features, of their g_k rows, and the range
        the export normalised the means with; the fine-tuning sets all three from the export it reads.
    """

    enabled: bool = False
    k: Annotated[int, POSITIVE] = 16
    num_heads: Annotated[int, POSITIVE] = 8
    dropout: Annotated[float, PROBABILITY] = 0.0
    layers: Annotated[tuple[int, ...], NON_NEGATIVE] = ()
    shared: bool = False
    knn_chunk: Annotated[int, POSITIVE] = 256
    gaussian_dims: Annotated[int, POSITIVE] = 128
    param_dims: Annotated[int, POSITIVE] = 11 + 3 * 16  # sqs.model.interaction.param_dims(16): SH degree 3 colours
    pc_range: Annotated[tuple[float, ...], BOX] = DEFAULT_PC_RANGE
