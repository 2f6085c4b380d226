"""Does temporal sampling give velocity? The 8-frame detector against the single-frame one, equal steps and seed.

    python bench/temporal_velocity.py [--steps 300] [--seed 0] [--scenes 4] [--out /tmp/temporal]

Synthetic scenes with moving actors and 12 Hz camera sweeps (`sqs synth --sweeps`: the last scene is val) are
ingested with frame stores; the `tiny` detector is fine-tuned for `--steps` steps from the same seed twice,
with num_frames 1 (the baseline, regressing velocity from one frame) and 8 (the keyframe and 7 past frames by
SparseBEV's rule), and both are scored on the val scene with this project's detection metric, which equals
the nuScenes devkit's (sqs/eval/detection.py). Prints one JSON line per model (mAVE, mAP, NDS, mATE, step
time) and the mAVE difference; the figures go into the closing note of the issue that asked for them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402


def emit(**fields) -> None:
    print(json.dumps(fields), flush=True)


def make_data(folder: Path, scenes: int, seed: int) -> Path:
    import ray

    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    if not (folder / "data" / "samples.parquet").exists():
        write_dataset(folder / "src", scenes=scenes, samples_per_scene=6, seed=seed, image_size=(144, 256),
                      sweeps=True)  # fmt: skip
        if not ray.is_initialized():
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
        ingest(folder / "src", "nuscenes", folder / "data", image_size=(64, 176), sweeps=True, progress=False)
    return folder / "data"


def run(data: Path, folder: Path, frames: int, steps: int, seed: int) -> dict:
    from sqs.eval.detection import evaluate, load_ground_truth, read_annotation_extras
    from sqs.infer.predict_detection import predict
    from sqs.train.finetune_detection import DETECTION, load_trained
    from sqs.train.finetune_detection_config import DetectionFinetuneConfig
    from ray.train import ScalingConfig

    from sqs.train.loop import fit

    cfg = DetectionFinetuneConfig(preset="tiny", steps=steps, checkpoint_every=steps, log_every=10, seed=seed,
                                  split="train", lr=1e-3, warmup_steps=20, warmup_init_lr=1e-4,
                                  model=dict(num_frames=frames, image_size=(64, 176)))  # fmt: skip
    log = folder / f"frames{frames}"
    started = time.perf_counter()
    summary = fit(DETECTION, cfg, str(data), None, log, scaling_config=ScalingConfig(num_workers=1),
                  storage_path=str(folder / f"work{frames}"), threads=torch.get_num_threads())  # fmt: skip
    wall = time.perf_counter() - started
    model, _ = load_trained(log)
    extras = read_annotation_extras(data.parent / "src", "v1.0-mini")
    scores = {}
    for split in ("val", "train"):  # held out, and the samples it was fitted on
        m = evaluate(predict(model, data, split), load_ground_truth(data, split, annotations=extras))
        car = m["per_class"]["car"]
        scores[split] = {"mAVE": m["mAVE"], "mAP": m["mAP"], "NDS": m["NDS"], "mATE": m["mATE"],
                         "car_AP": car["mAP"], "car_vel_err": car.get("vel_err")}  # fmt: skip
    step_s = [json.loads(x)["step_s"] for x in (log / "metrics.jsonl").read_text().splitlines() if "step_s" in x]
    return {"bench": "temporal_velocity", "frames": frames, "steps": steps, "seed": seed, **scores,
            "final_loss": summary["loss"], "wall_s": round(wall, 1),
            "median_step_s": round(statistics.median(step_s), 3) if step_s else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("/tmp/sqs-temporal-velocity"))
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    data = make_data(args.out, args.scenes, args.seed)
    rows = [run(data, args.out, frames, args.steps, args.seed) for frames in (1, 8)]
    for row in rows:
        emit(**row, role="baseline" if row["frames"] == 1 else "temporal")
    emit(bench="temporal_velocity_delta", **{f"{split}_mAVE_8_minus_1": rows[1][split]["mAVE"] - rows[0][split]["mAVE"]
                                             for split in ("val", "train")})


if __name__ == "__main__":
    main()
