"""The 13 nuScenes v1.0 JSON tables, as rows in the devkit's schema (docs/schema_nuscenes.md), and their writer.

Tokens are 32 hex digits derived from what a row stands for (md5 of its key), so a dataset is byte-identical for a
seed. Rotations are quaternions [w, x, y, z], translations metres, timestamps integer microseconds.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from sqs.data.geometry import matrix_to_quat
from sqs.data.synthetic.classes import ATTRIBUTES, CATEGORIES, VISIBILITY
from sqs.data.synthetic.rig import Sensor

TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log", "map", "category",
          "attribute", "visibility", "instance", "sample_annotation")


def token(*key) -> str:
    """A 32-hex-digit token for a row identified by `key` (any printable parts)."""
    return hashlib.md5("/".join(str(k) for k in key).encode()).hexdigest()


def pose_fields(T: np.ndarray) -> dict:
    """translation [3] and rotation [w, x, y, z] of a rigid (4, 4) transform, as plain floats."""
    return {"translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in matrix_to_quat(T[:3, :3])]}


def link(rows: list[dict]) -> None:
    """Chain rows in order through their `prev` and `next` tokens ("" at both ends)."""
    for i, row in enumerate(rows):
        row["prev"] = rows[i - 1]["token"] if i > 0 else ""
        row["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""


class Tables:
    """Rows of the 13 tables, collected while a dataset is generated, then written as `<folder>/<table>.json`."""

    def __init__(self):
        self.rows: dict[str, list[dict]] = {name: [] for name in TABLES}

    def add(self, table: str, row: dict) -> str:
        """Append a row (it must carry its token) and return its token."""
        self.rows[table].append(row)
        return row["token"]

    def counts(self) -> dict[str, int]:
        return {name: len(rows) for name, rows in self.rows.items()}

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, rows in self.rows.items():
            with open(folder / f"{name}.json", "w") as f:
                json.dump(rows, f, indent=1)


def add_vocabulary(tables: Tables, modalities: dict[str, str]) -> None:
    """The tables every dataset shares: sensor (channel -> modality), category, attribute and visibility."""
    for channel, modality in modalities.items():
        tables.add("sensor", {"token": sensor_token(channel), "channel": channel, "modality": modality})
    for name, description in CATEGORIES.items():
        tables.add("category", {"token": category_token(name), "name": name, "description": description})
    for name, description in ATTRIBUTES.items():
        tables.add("attribute", {"token": attribute_token(name), "name": name, "description": description})
    for level_token, (level, description) in VISIBILITY.items():
        tables.add("visibility", {"token": level_token, "level": level, "description": description})


def sensor_token(channel: str) -> str:
    return token("sensor", channel)


def category_token(name: str) -> str:
    return token("category", name)


def attribute_token(name: str) -> str:
    return token("attribute", name)


def calibrated_sensor_row(key: tuple, sensor: Sensor) -> dict:
    return {
        "token": token("calibrated_sensor", *key, sensor.channel),
        "sensor_token": sensor_token(sensor.channel),
        "translation": list(sensor.translation),
        "rotation": list(sensor.rotation),
        "camera_intrinsic": [] if sensor.intrinsics is None else sensor.intrinsics.tolist(),
    }
