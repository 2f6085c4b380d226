"""Which past camera frames a keyframe gets: SparseBEV's rule.

MCG-NJU/SparseBEV `loaders/pipelines/loading.py` (`LoadMultiViewImageFromMultiSweeps.load_offline`) takes
`sweeps_num` past frames from `sweeps['prev']`, the camera frames before the keyframe, most recent first:
  - none before the keyframe (a scene's first): the keyframe itself, repeated;
  - test: every 6th frame, choices (k + 1) * 6 - 1 for k < K, each clipped to the earliest frame there is;
  - training with at most K frames before it: all of them, then the earliest repeated;
  - training otherwise: one interval drawn uniformly from [min(4, m), m], m = min(8, P // K) for P frames
    before the keyframe, and choices (k + 1) * interval - 1.
SparseBEV's configs take K = 7 (8 frames with the keyframe). Its `prev` list (`loaders/nuscenes_dataset.py`,
`collect_sweeps`) is every camera frame before the keyframe back to the scene's first keyframe, sweeps and
keyframes alike, as the rows of a frame store are; it stops collecting after about 60, which this rule never
reaches past (8 x 7 = 56). Where the chosen frame of a camera could not be
read (its file missing or damaged, quarantined at ingest), SparseBEV steps one frame towards the keyframe; this
steps on until a frame exists (the keyframe itself always does).
"""

from __future__ import annotations

import numpy as np

TRAIN_INTERVAL = (4, 8)  # camera frames, both ends drawn
TEST_INTERVAL = 6
SPARSEBEV_FRAMES = 7  # past frames per keyframe in SparseBEV's configs


def choose(before: int, count: int, train: bool, rng: np.random.Generator | None = None) -> list[int]:
    """`count` past frames as frames back from the keyframe (1 = the frame just before it; 0 = the keyframe
    itself, when none is before it), oldest last, for a keyframe with `before` frames before it in its scene."""
    if count <= 0:
        return []
    if before <= 0:
        return [0] * count
    if not train:
        choices = [(k + 1) * TEST_INTERVAL - 1 for k in range(count)]
    elif before <= count:
        choices = list(range(before)) + [before - 1] * (count - before)
    else:
        high = min(before // count, TRAIN_INTERVAL[1])
        low = min(high, TRAIN_INTERVAL[0])
        interval = int((rng or np.random.default_rng()).integers(low, high + 1))
        choices = [(k + 1) * interval - 1 for k in range(count)]
    return [min(c, before - 1) + 1 for c in sorted(choices)]


def rows(keyframe_rows: np.ndarray, back: list[int], present: np.ndarray) -> np.ndarray:
    """(K, N) store rows of the chosen past frames: camera n's frame `back[k]` before its keyframe row, or the
    nearest later one that exists. `keyframe_rows` (N,), `present` (F, N) bool (the store's)."""
    out = np.zeros((len(back), len(keyframe_rows)), dtype=np.int64)
    for k, b in enumerate(back):
        for n, key in enumerate(int(r) for r in keyframe_rows):
            f = max(key - b, 0)
            while f < key and not present[f, n]:
                f += 1
            out[k, n] = f
    return out
