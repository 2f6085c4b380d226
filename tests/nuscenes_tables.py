"""A test helper: the keyframes of a nuScenes-layout dataset (synthetic ones included) and their files."""

import json
from pathlib import Path


def keyframe_files(root: Path, version: str = "v1.0-mini") -> list[tuple[str, dict]]:
    """(sample token, {channel: sample_data row}) of every keyframe, by scene, then time."""
    tables = {n: json.loads((root / version / f"{n}.json").read_text())
              for n in ("sample", "sample_data", "calibrated_sensor", "sensor")}  # fmt: skip
    sensor = {s["token"]: s["channel"] for s in tables["sensor"]}
    channel = {c["token"]: sensor[c["sensor_token"]] for c in tables["calibrated_sensor"]}
    by_sample = {}
    for sd in tables["sample_data"]:
        if sd["is_key_frame"]:
            by_sample.setdefault(sd["sample_token"], {})[channel[sd["calibrated_sensor_token"]]] = sd
    order = sorted(tables["sample"], key=lambda s: (s["scene_token"], s["timestamp"]))
    return [(s["token"], by_sample[s["token"]]) for s in order]
