"""Dataset cards: where a dataset lives and how to read it, as plain TOML in `datasets/`."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from sqs.data.files import read_capped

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
MAX_CARD_BYTES = 1 << 20  # a card is a few lines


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
        for name in ("name", "format", "root", "version", "occupancy_root"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"dataset card {self.name!r}: {name} must be a string, "
                                 f"got {_shown(getattr(self, name))}")
        if self.format not in FORMATS:
            raise ValueError(f"dataset card {self.name!r}: format {self.format!r} is not one of {FORMATS}")
        # a string where a list belongs would be read as its characters: "CAM_FRONT" as C, A, M, ...
        if not isinstance(self.cameras, list) or not self.cameras or not all(isinstance(c, str) and c
                                                                              for c in self.cameras):
            raise ValueError(f"dataset card {self.name!r}: cameras must be a non-empty list of channel names, "
                             f"got {_shown(self.cameras)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"dataset card {self.name!r}: cameras names a channel twice: {self.cameras}")
        if not isinstance(self.splits, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                        for k, v in self.splits.items()):
            raise ValueError(f"dataset card {self.name!r}: splits must be a table of role = \"split name\", "
                             f"got {_shown(self.splits)}")


def _shown(value, limit: int = 80) -> str:
    """`repr(value)`, cut to `limit` characters: a 10 MB value must not become a 10 MB message."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def load_card(path: str | Path) -> DatasetCard:
    """Read a dataset card; anything wrong in it (its TOML, an unknown key, a field's type) is a ValueError
    naming the file."""
    path = Path(path)
    try:
        raw = tomllib.loads(read_capped(path, MAX_CARD_BYTES, "dataset card").decode())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a TOML dataset card ({e})") from None
    except RecursionError:
        raise ValueError(f"{path}: not a TOML dataset card (nested too deeply)") from None
    except ValueError as e:  # a FIFO, a device, too large
        raise ValueError(f"{path}: {e}") from None
    known = {f.name for f in fields(DatasetCard)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"{path}: unknown dataset card keys {unknown}; expected some of {sorted(known)}")
    if "name" not in raw or "format" not in raw:
        raise ValueError(f"{path}: a dataset card needs 'name' and 'format'")
    try:
        return DatasetCard(**raw)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
