"""The export stage's parameters (ExportConfig); no torch here. The export is sqs/infer/export.py."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import NON_NEGATIVE, POSITIVE, PROBABILITY


@dataclass
class ExportConfig:
    """The export stage's parameters.

    alpha_thresh: keep Gaussians with opacity >= this. The paper filters "anchors with low opacity" and gives
        no value; 0.05 drops the Gaussians pre-training switched off (they add under 5% of a ray's colour at
        their centre) and keeps faint ones that still shape depth. 0 keeps all K.
    flip_views: also export the flipped view (sqs/infer/export.py, "Views"); None (the default) = as the
        pipeline's fine-tunings that read the queries need: on when one flips, off when none does (decided by
        sqs/pipeline/graph.py); without a pipeline, on.
    input_size: (H, W) the images are resized to before the network; None = the pre-training's input_size
        (what the frozen model was trained on), else the shards' size.
    workers: shard tasks in flight (0: one per CPU of the cluster).
    num_gpus: GPUs per shard task (0 = CPU, one core per task).
    """

    alpha_thresh: Annotated[float, PROBABILITY] = 0.05
    flip_views: bool | None = None
    input_size: Annotated[tuple[int, int], POSITIVE] | None = None
    workers: Annotated[int, NON_NEGATIVE] = 0
    num_gpus: Annotated[float, NON_NEGATIVE] = 0.0

    def __post_init__(self):
        if not 0.0 <= self.alpha_thresh < 1.0:
            raise ValueError(f"alpha_thresh: expected a value in [0, 1), got {self.alpha_thresh}")
