"""Dataset cards: where a dataset lives and how to read it, as plain TOML in `datasets/`."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

# The order the shards store cameras in (nuScenes' own sensor ring, clockwise from the front).
NUSCENES_CAMERAS = [
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
]

FORMATS = ("nuscenes", "mmdet3d", "synthetic", "mcap")


@dataclass
class DatasetCard:
    """One dataset: its format, its root and the splits a pipeline trains and evaluates on.

    `splits` maps the pipeline's role ("train", "val") to the dataset's own split name.
    `root` and `occupancy_root` may be empty for a synthetic card (the pipeline generates the data).
    """

    name: str
    format: str
    root: str = ""
    version: str = ""
    occupancy_root: str = ""
    cameras: list[str] = field(default_factory=lambda: list(NUSCENES_CAMERAS))
    splits: dict[str, str] = field(default_factory=lambda: {"train": "train", "val": "val"})

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ValueError(f"dataset card {self.name!r}: format {self.format!r} is not one of {FORMATS}")


def load_card(path: str | Path) -> DatasetCard:
    """Read a dataset card; unknown keys are an error naming the file and the key."""
    path = Path(path)
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    known = {f.name for f in fields(DatasetCard)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"{path}: unknown dataset card keys {unknown}; expected some of {sorted(known)}")
    if "name" not in raw or "format" not in raw:
        raise ValueError(f"{path}: a dataset card needs 'name' and 'format'")
    return DatasetCard(**raw)
