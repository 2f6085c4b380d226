"""Label fractions (the paper's Fig. 4): which training samples keep their labels when fine-tuning sees only a
share of them.

The subset of a fraction f is the first ceil(f x N) entries of one permutation seeded by `label_seed`, so the
10 % subset lies inside the 25 % one, which lies inside the 50 % one: a data-efficiency curve compares nested
sets, not four unrelated draws. Occupancy and detection fine-tuning choose theirs the same way, and write it
into their output (`labelled_samples.json`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

SUBSET = "labelled_samples.json"


def label_subset(num_samples: int, fraction: float, seed: int) -> list[int]:
    """The labelled sample positions of a fraction, sorted: nested across fractions for one seed; at least one."""
    order = np.random.default_rng([seed, 0x5150]).permutation(num_samples)
    return sorted(order[: max(1, math.ceil(fraction * num_samples - 1e-9))].tolist())


def write_label_subset(log_dir: str | Path, dataset, positions: list[int], fraction: float, seed: int) -> None:
    """Record which training samples of `dataset` (a ShardDataset) carried labels: fraction, seed, tokens."""
    tokens = [dataset.rows[p]["token"] for p in positions]
    (Path(log_dir) / SUBSET).write_text(json.dumps({"fraction": fraction, "seed": seed, "of": len(dataset),
                                                    "tokens": tokens}))  # fmt: skip
