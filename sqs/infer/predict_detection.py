"""Detection inference: a fine-tuned detector's boxes for every sample of a split, as nuScenes results.

    results = predict(model, data_root, "val", export_dir)   # {token: [nuScenes result boxes]}, global frame

The metrics are sqs/eval/detection.py's, over these results and the split's ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from sqs.data.dataset import ShardDataset
from sqs.model.detector import SparseBEVDetector
from sqs.model.exported_queries import ExportedQueries
from sqs.train.finetune_detection import DETECTION, DetectionSamples


@torch.no_grad()
def predict(model: SparseBEVDetector, data_root: str | Path, split: str | None = None,
            export_dir: str | Path | None = None, batch_size: int = 1, device="cpu",
            max_samples: int = 0) -> dict[str, list[dict]]:  # fmt: skip
    """Detections of every sample of `split` (None: all; `max_samples` > 0: its first n) as nuScenes result boxes,
    global frame, keyed by sample token in dataset order (sqs/eval/nuscenes_json.py); with the interaction, the
    exported queries of `export_dir` (plain view); a multi-frame detector reads its past frames by SparseBEV's test
    rule (every 6th camera frame). Unflipped, in eval mode."""
    from sqs.eval.nuscenes_json import sample_results

    dataset = ShardDataset(data_root, split=split, past_frames=model.cfg.num_frames - 1, train=False)
    queries = ExportedQueries(export_dir) if model.cfg.interaction.enabled else None
    if model.cfg.interaction.enabled and export_dir is None:
        raise ValueError("predict: the detector uses the query interaction; pass the export folder")
    count = min(len(dataset), max_samples) if max_samples > 0 else len(dataset)
    samples = DetectionSamples(dataset, list(range(count)), model.cfg.pc_range, queries, training=False)
    loader = DataLoader(samples, batch_size=batch_size, shuffle=False, collate_fn=samples.collate)
    model.to(device).eval()
    results = {}
    for batch in loader:
        batch = DETECTION.to_device(batch, device)
        out = model(batch["images"], batch["intrinsics"], batch["cam2lidar"], pretrained=batch.get("pretrained"),
                    time_diff=batch.get("time_diff"))  # fmt: skip
        for token, det, l2e, e2g in zip(batch["tokens"], model.predict(out), batch["lidar2ego"], batch["ego2global"]):
            d = {k: v.cpu().numpy() for k, v in det.items()}
            results[token] = sample_results(token, d["centers"], d["sizes"], d["yaws"], d["velocities"], d["scores"],
                                            d["labels"], np.asarray(l2e), np.asarray(e2g))  # fmt: skip
    return results
