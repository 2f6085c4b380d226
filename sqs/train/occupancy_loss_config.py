"""The occupancy loss's configuration (OccupancyLossConfig); no torch here. The loss is
sqs/train/occupancy_loss.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import NON_NEGATIVE


@dataclass(frozen=True)
class OccupancyLossConfig:
    """ce_weight, lovasz_weight: GaussianFormer's 10 and 1; class_weighted: use `class_weights()` in CE;
    all_layers: supervise every decoder layer, the loss being the mean of the layers' losses (GaussianFormer's
    `apply_loss_type='all'`, gs144000), instead of the last layer's alone (gs25600)."""

    ce_weight: Annotated[float, NON_NEGATIVE] = 10.0
    lovasz_weight: Annotated[float, NON_NEGATIVE] = 1.0
    class_weighted: bool = True
    all_layers: bool = False
