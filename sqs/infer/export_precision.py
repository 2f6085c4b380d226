"""How much the query interaction's output changes when an export stores a field in float16 instead of float32.

The export (sqs/infer/export.py) stores the query features and colours in float16; this measures whether the
geometry (means, scales, quaternions, opacities) can follow. The measure: one QueryInteraction (the paper's
widths: D = 128, SH degree 3 rows, k = 16) at its initialisation, run on a synthetic export at the paper's
density (25,600 Gaussians in the 100 x 100 x 8 m range; `count` and `box` scale it down at the same density),
once with every field as float32 and once with the chosen fields rounded to float16 and read back. Reported:
the largest and the root-mean-square difference of the outputs, and the share of task queries whose set of k
neighbours changed. The yardstick is what the float16 features already cost (`fields=("feats",)`): a field
whose rounding changes the output no more than that is stored as float16 (sqs/infer/export.py FLOAT16_FIELDS),
the others stay float32. bench/paper_scale.py prints these at full size; tests/test_export_compact.py holds them
at a small size.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from sqs.model.interaction import QueryInteraction, gaussian_params, knn
from sqs.model.interaction_config import DEFAULT_PC_RANGE

PAPER_COUNT = 25_600
PAPER_BOX = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)  # metres


def synthetic_export(count: int = PAPER_COUNT, box: Sequence[float] = PAPER_BOX, num_sh: int = 16,
                     dims: int = 128, seed: int = 0) -> dict[str, np.ndarray]:  # fmt: skip
    """One sample's kept Gaussians as the export stores them, float32: means uniform in `box` (metres), scales
    in GaussianFormer's 0.08-0.64 m, unit quaternions, opacities in [0.05, 1), colours, features N(0, 1)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
    quats = rng.normal(size=(count, 4))
    return {"means": lo + rng.random((count, 3)) * (hi - lo), "scales": 0.08 + rng.random((count, 3)) * 0.56,
            "quats": quats / np.linalg.norm(quats, axis=1, keepdims=True),
            "opacities": 0.05 + rng.random(count) * 0.95, "colors": rng.normal(size=(count, 3 * num_sh)) * 0.5,
            "feats": rng.normal(size=(count, dims))}  # fmt: skip


def as_float16(sample: dict[str, np.ndarray], fields: Sequence[str]) -> dict[str, np.ndarray]:
    """`sample` float32, with `fields` rounded to float16 and read back as float32 (what a reader gets)."""
    return {k: v.astype(np.float16 if k in fields else np.float32).astype(np.float32) for k, v in sample.items()}


@torch.no_grad()
def interaction_error(fields: Sequence[str], count: int = PAPER_COUNT, box: Sequence[float] = PAPER_BOX,
                      queries: int = 4096, seed: int = 0) -> dict:  # fmt: skip
    """The interaction's output with `fields` in float16 against all float32 (module docstring).

    Returns {"fields", "max_abs", "rms", "output_rms" (the outputs' own RMS, for scale), "neighbours_changed"
    (share of task queries whose k-neighbour set differs)}."""
    torch.manual_seed(seed)
    base = synthetic_export(count, box, seed=seed)
    module = QueryInteraction(128, 128, 11 + 3 * 16, k=16, num_heads=8, pc_range=DEFAULT_PC_RANGE).eval()
    rng = np.random.default_rng(seed + 1)
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
    task_pos = torch.tensor(lo + rng.random((1, queries, 3)) * (hi - lo), dtype=torch.float32)
    task = torch.randn(1, queries, 128)

    def run(sample):
        t = {k: torch.from_numpy(v)[None] for k, v in sample.items()}
        params = gaussian_params(t["means"], t["scales"], t["quats"], t["opacities"], t["colors"], DEFAULT_PC_RANGE)
        out = module(task, task_pos, t["feats"], params, t["means"])
        idx, _, _ = knn(task_pos, t["means"], module.k)
        return out, idx.sort(-1).values

    ref, ref_idx = run(as_float16(base, ()))
    out, idx = run(as_float16(base, fields))
    diff = (out - ref).abs()
    return {"fields": list(fields), "max_abs": float(diff.max()), "rms": float(diff.square().mean().sqrt()),
            "output_rms": float(ref.square().mean().sqrt()),
            "neighbours_changed": float((idx != ref_idx).any(-1).float().mean())}  # fmt: skip
