"""The export's output, read back: one sample's kept Gaussian queries, batches of them, the export's config.

    queries = ExportedQueries(export_dir)
    sample = queries.sample(shard, row, flipped, token)      # numpy arrays of that sample's kept Gaussians
    batch = queries.batch([sample, ...])                      # sqs.model.interaction.PretrainedQueries, padded

The layout is written by sqs/infer/export.py (its docstring lists the arrays); every fine-tuning head with the
query interaction (sqs/train/) and its evaluation (sqs/infer/) read it through this module. It stands on the
model's floor, beside the interaction (sqs/model/interaction.py) whose input it builds, so that both read it from
below.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
import zarr

from sqs.model.interaction import PretrainedQueries, gaussian_params

FORMAT_VERSION = 2  # 2: scales, quats, opacities stored float16 (sqs/infer/export.py, "Precision")
QUERIES_DIR = "queries"
BACKBONE = "backbone.pt"
CONFIG = "config.json"
VIEWS = ("plain", "flipped")
PARAM_FIELDS = ("means", "scales", "quats", "opacities", "colors")  # what a g_k row is built from


def read_config(export_dir: str | Path) -> dict:
    """An export folder's config.json: model (ModelConfig fields), input_size, alpha_thresh, views,
    feature_dims, param_dims, max_gaussians, pc_range, shards."""
    path = Path(export_dir) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{export_dir}: no {CONFIG}; expected an export stage's output folder")
    return json.loads(path.read_text())


def mirror_y(means: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaussians of the mirrored world (y -> -y): R' = F R F with F = diag(1, -1, 1), i.e. q' = (w, -x, y, -z)."""
    return means * np.array([1, -1, 1], np.float32), quats * np.array([1, -1, 1, -1], np.float32)


class ExportedQueries:
    """Reads an export folder: `sample(shard, row, flipped)` -> one sample's kept Gaussians; `batch([...])` ->
    PretrainedQueries padded to the batch's largest count. Stores open lazily, once per process."""

    def __init__(self, export_dir: str | Path):
        self.root = Path(export_dir)
        self.config = read_config(self.root)
        self.pc_range = tuple(self.config["pc_range"])
        self.flip_views = "flipped" in self.config["views"]
        self._groups: dict = {}
        self._index: dict[str, tuple[str, int]] | None = None  # token -> (shard, row), built on first need
        self._pid = os.getpid()

    def _group(self, shard: str):
        if self._pid != os.getpid():  # opened stores must not cross a fork into DataLoader workers
            self._groups, self._pid = {}, os.getpid()
        if shard not in self._groups:
            path = self.root / QUERIES_DIR / shard
            if not path.exists():
                raise KeyError(f"{self.root}: no exported queries for shard {shard} (was the export run on this "
                               f"dataset?)")  # fmt: skip
            self._groups[shard] = zarr.open_group(str(path), mode="r")
        return self._groups[shard]

    def __getstate__(self):  # opened stores stay in their process (DataLoader workers, Ray)
        return {**self.__dict__, "_groups": {}}

    def _where(self, token: str) -> tuple[str, int] | None:
        """(shard, row) of `token` in this export, or None; the index is read once, from the stores' tokens."""
        if self._index is None:
            self._index = {}
            for path in sorted((self.root / QUERIES_DIR).glob("*.zarr")):
                for row, t in enumerate(zarr.open_group(str(path), mode="r").attrs["tokens"]):
                    self._index[t] = (path.name, row)
        return self._index.get(token)

    def sample(self, shard: str, row: int, flipped: bool = False, token: str | None = None) -> dict:
        """{"means" (n, 3), "scales", "quats", "opacities" (n,), "colors" (n, C), "feats" (n, D), "index"}, numpy;
        `token`, when given, is checked against the store's (the alignment with the shard). A dataset ingested
        apart from the export's (detection training reads shards at the augmentation's cover size, the export
        the test-time crop's: sqs/train/detection_augment.py) names other shards: its sample is then found by
        token."""
        path = self.root / QUERIES_DIR / shard
        aligned = path.exists() and (token is None or self._group(shard).attrs["tokens"][row] == token)
        if not aligned and token is not None:
            found = self._where(token)
            if found is None:
                held = f"{shard} row {row} holds {self._group(shard).attrs['tokens'][row]}" if path.exists() else \
                    f"no {shard}"
                raise ValueError(f"{self.root}/{QUERIES_DIR}: {held} and no store holds {token}: the export is of "
                                 f"another dataset")  # fmt: skip
            shard, row = found
        g = self._group(shard)
        view = 1 if flipped and self.flip_views else 0
        n = int(g["count"][row, view])
        out = {name: g[name][row, view, :n] for name in ("means", "scales", "quats", "opacities", "colors", "feats",
                                                          "index")}  # fmt: skip
        if flipped and not self.flip_views:
            out["means"], out["quats"] = mirror_y(out["means"], out["quats"])
        return out

    def batch(self, samples: list[dict]) -> PretrainedQueries:
        """PretrainedQueries (B, G = the largest count, at least 1) from `sample` results; float32 features."""
        g = max(1, max(len(s["opacities"]) for s in samples))
        b, d = len(samples), self.config["feature_dims"]
        feats, params = torch.zeros(b, g, d), torch.zeros(b, g, self.config["param_dims"])
        means, mask = torch.zeros(b, g, 3), torch.zeros(b, g, dtype=torch.bool)
        for i, s in enumerate(samples):
            n = len(s["opacities"])
            if n == 0:
                continue
            t = {k: torch.from_numpy(np.asarray(s[k], np.float32)) for k in PARAM_FIELDS + ("feats",)}
            m = t["means"]
            feats[i, :n] = t["feats"]
            params[i, :n] = gaussian_params(m, t["scales"], t["quats"], t["opacities"], t["colors"], self.pc_range)
            means[i, :n], mask[i, :n] = m, True
        return PretrainedQueries(feats=feats, params=params, means=means, mask=mask)

