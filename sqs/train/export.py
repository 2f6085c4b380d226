"""Export: the frozen pre-trained model's Gaussian queries for every sample, and its image encoder's weights.

SQS fine-tuning reads, per sample, what the frozen pre-training network infers from that sample's images
(paper §3.5): its last layer's Gaussians (mean, scale, rotation, opacity, colour) and their query features.
Running that network inside every fine-tuning step would cost a second forward pass per step and per variant;
it is frozen, so this stage runs it once per sample and stores the results.

Output folder:
    queries/<shard name>.zarr   one zarr v3 group per ingest shard, same name, same rows (row r = the shard's row r)
    backbone.pt                 the backbone + FPN weights (`backbone.*`, `fpn.*` keys, plain tensors)
    config.json                 the pre-trained ModelConfig, input size, α_thresh, views, widths (see `read_config`)

Arrays of one store (S samples, V views, K = the pre-trained model's Gaussian count, D its query width):
    count      int32   (S, V)           Gaussians kept (opacity >= α_thresh)
    index      int32   (S, V, K)        their anchor index in the pre-trained model, ascending
    means      float32 (S, V, K, 3)     metres, the sample's LiDAR frame (of that view)
    scales     float32 (S, V, K, 3)     metres
    quats      float32 (S, V, K, 4)     unit, w x y z, Σ = R S² Rᵀ
    opacities  float32 (S, V, K)
    colors     float32 (S, V, K, C)     C = 3 (RGB) or 3 x SH coefficients, coefficient-major
    feats      float16 (S, V, K, D)     the last decoder layer's query features
Padding: a sample keeps a variable number of Gaussians, so each row holds its `count` kept Gaussians first and
zeros after them (pad + count rather than CSR offsets: a row is one fixed-shape chunk, so a reader fetches one
sample with one chunk read and batches pad to the batch's largest count without re-indexing; the zero padding
costs almost nothing after zstd). Chunks: one per sample (all views). float16 features: half the bytes, and
well inside the precision a frozen feature needs as an attention input.

Views: view 0 is the sample as ingested; with `flip_views`, view 1 is the horizontally flipped sample
(sqs.data.dataset.flip_sample: the mirrored world through mirrored cameras), so that fine-tuning with flip
augmentation reads what the frozen model sees in the flipped images, as running it online would give. Without
it, a flipped fine-tuning sample gets view 0 mirrored (y -> -y, quaternion (w, -x, y, -z)) with unchanged
features, an approximation.

Each store is written whole by one Ray task into a temporary name and renamed into place (sqs.data.shard
.write_shard); a rerun skips the stores that exist, so an interrupted export resumes shard by shard.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
import zarr

from sqs.data.dataset import ShardDataset
from sqs.data.shard import remove_stale_temporaries, write_shard
from sqs.model.interaction import PretrainedQueries, gaussian_params
from sqs.model.pretrainer import ModelConfig, SQSPretrainer
from sqs.train.pretrain import _tuples, network_inputs

log = logging.getLogger("sqs.train.export")

FORMAT_VERSION = 1
QUERIES_DIR = "queries"
BACKBONE = "backbone.pt"
CONFIG = "config.json"
VIEWS = ("plain", "flipped")


@dataclass
class ExportConfig:
    """The export stage's parameters.

    alpha_thresh: keep Gaussians with opacity >= this. The paper filters "anchors with low opacity" and gives
        no value; 0.05 drops the Gaussians pre-training switched off (they add under 5% of a ray's colour at
        their centre) and keeps faint ones that still shape depth. 0 keeps all K.
    flip_views: also export the flipped view (see the module docstring).
    input_size: (H, W) the images are resized to before the network; None = the pre-training's input_size
        (what the frozen model was trained on), else the shards' size.
    batch_size: samples per forward pass inside a task.
    workers: shard tasks in flight (0: one per CPU of the cluster).
    num_gpus: GPUs per shard task (0 = CPU, one core per task).
    """

    alpha_thresh: float = 0.05
    flip_views: bool = True
    input_size: tuple[int, int] | None = None
    batch_size: int = 1
    workers: int = 0
    num_gpus: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.alpha_thresh < 1.0:
            raise ValueError(f"alpha_thresh: expected a value in [0, 1), got {self.alpha_thresh}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")


def read_pretrained(folder: str | Path) -> tuple[dict, ModelConfig, tuple[int, int] | None]:
    """A pretrain output folder -> (state dict, ModelConfig, its input_size or None).

    config.json is the pretrain stage's ({"pretrain": {"model": ModelConfig fields, "input_size": ...}, ...}) or a
    bare ModelConfig dict."""
    folder = Path(folder)
    for name in ("model.pt", CONFIG):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder}: no {name}; expected a pretrain stage's output folder")
    raw = json.loads((folder / CONFIG).read_text())
    pre = raw.get("pretrain", {})
    fields = pre.get("model", raw)
    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise ValueError(f"{folder / CONFIG}: unknown ModelConfig field {unknown[0]!r}")
    cfg = ModelConfig(**_tuples(fields))
    size = pre.get("input_size")
    state = torch.load(folder / "model.pt", map_location="cpu", weights_only=True)
    return state, cfg, (tuple(size) if size else None)


def _samples_by_shard(dataset_dir: Path) -> dict[str, list[int]]:
    """shard name -> the samples.parquet positions of its rows, in row order (checked dense: 0..S-1)."""
    table = pq.read_table(dataset_dir / "samples.parquet", columns=["shard", "row"]).to_pylist()
    shards: dict[str, list[tuple[int, int]]] = {}
    for i, r in enumerate(table):
        shards.setdefault(r["shard"], []).append((r["row"], i))
    out = {}
    for name, rows in sorted(shards.items()):
        rows.sort()
        if [r for r, _ in rows] != list(range(len(rows))):
            raise ValueError(f"{dataset_dir}/samples.parquet: shard {name} rows are not 0..{len(rows) - 1}")
        out[name] = [i for _, i in rows]
    return out


@torch.no_grad()
def export_shard(state: dict, model_cfg: ModelConfig, dataset_dir: str, shard: str, positions: list[int],
                 out_path: str, cfg: ExportConfig, input_size) -> dict:  # fmt: skip
    """Run the frozen model over one shard's samples (every view) and write its query store at `out_path`.
    Returns {"samples", "kept_mean", "kept_min", "kept_max", "seconds"}."""
    start = time.perf_counter()
    device = torch.device("cuda" if cfg.num_gpus > 0 and torch.cuda.is_available() else "cpu")
    model = SQSPretrainer(model_cfg)
    model.load_state_dict(state)
    model.to(device).eval()
    views = [ShardDataset(dataset_dir)] + ([ShardDataset(dataset_dir, flip_prob=1.0)] if cfg.flip_views else [])
    k, d = model_cfg.num_gaussians, model_cfg.embed_dims
    num_colors = 3 * model_cfg.layout.num_sh
    s, v = len(positions), len(views)
    arrays = {
        "count": np.zeros((s, v), np.int32), "index": np.zeros((s, v, k), np.int32),
        "means": np.zeros((s, v, k, 3), np.float32), "scales": np.zeros((s, v, k, 3), np.float32),
        "quats": np.zeros((s, v, k, 4), np.float32), "opacities": np.zeros((s, v, k), np.float32),
        "colors": np.zeros((s, v, k, num_colors), np.float32), "feats": np.zeros((s, v, k, d), np.float16),
    }  # fmt: skip
    tokens = []
    for vi, dataset in enumerate(views):
        for b0 in range(0, s, cfg.batch_size):
            items = [dataset[p] for p in positions[b0:b0 + cfg.batch_size]]
            if vi == 0:
                tokens += [it["token"] for it in items]
            images = torch.stack([it["images"] for it in items]).to(device)
            intrinsics = torch.stack([it["intrinsics"] for it in items]).to(device, torch.float32)
            cam2lidar = torch.stack([it["cam2lidar"] for it in items]).to(device, torch.float32)
            size = input_size or tuple(images.shape[2:4])
            images, intrinsics = network_inputs(images, intrinsics, tuple(size))  # as in pre-training
            out = model(images, intrinsics, cam2lidar)
            g = out.gaussians
            for j in range(len(items)):
                keep = (g.opacities[j] >= cfg.alpha_thresh).nonzero().squeeze(1)
                n, row = keep.numel(), b0 + j
                arrays["count"][row, vi] = n
                arrays["index"][row, vi, :n] = keep.cpu().numpy()
                arrays["means"][row, vi, :n] = g.means[j, keep].cpu().numpy()
                arrays["scales"][row, vi, :n] = g.scales[j, keep].cpu().numpy()
                arrays["quats"][row, vi, :n] = g.quats[j, keep].cpu().numpy()
                arrays["opacities"][row, vi, :n] = g.opacities[j, keep].cpu().numpy()
                arrays["colors"][row, vi, :n] = g.colors[j, keep].reshape(n, -1).cpu().numpy()
                arrays["feats"][row, vi, :n] = out.queries[j, keep].cpu().numpy().astype(np.float16)
    attrs = {"tokens": tokens, "views": list(VIEWS[:v]), "alpha_thresh": cfg.alpha_thresh, "shard": shard,
             "format_version": FORMAT_VERSION, "max_gaussians": k, "feature_dims": d,
             "color_dims": num_colors}  # fmt: skip
    write_shard(out_path, arrays, attrs)
    counts = arrays["count"].astype(np.float64)
    return {"samples": s, "kept_mean": float(counts.mean()), "kept_min": int(counts.min()),
            "kept_max": int(counts.max()), "seconds": time.perf_counter() - start}  # fmt: skip


def export(pretrain_dir: str | Path, dataset_dir: str | Path, out: str | Path, cfg: ExportConfig,
           progress=log.info) -> dict:  # fmt: skip
    """Export every shard of `dataset_dir` (an ingest output) with the model of `pretrain_dir` into `out`.

    One Ray task per shard (num_cpus 1, or cfg.num_gpus GPUs), at most `cfg.workers` in flight; the model's
    weights travel once through the object store. Stores already complete are kept. Returns the summary
    metrics (samples, shards, views, kept Gaussians per sample: mean / min / max, of K, seconds).
    """
    import ray

    start = time.perf_counter()
    pretrain_dir, dataset_dir, out = Path(pretrain_dir), Path(dataset_dir), Path(out)
    state, model_cfg, pre_size = read_pretrained(pretrain_dir)
    input_size = tuple(cfg.input_size) if cfg.input_size else pre_size
    queries = out / QUERIES_DIR
    queries.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(queries)
    shards = _samples_by_shard(dataset_dir)

    torch.save({k: v for k, v in state.items() if k.split(".", 1)[0] in ("backbone", "fpn")}, out / BACKBONE)
    (out / CONFIG).write_text(json.dumps({
        "format_version": FORMAT_VERSION, "model": dataclasses.asdict(model_cfg),
        "input_size": list(input_size) if input_size else None, "alpha_thresh": cfg.alpha_thresh,
        "views": list(VIEWS[:1 + cfg.flip_views]), "feature_dims": model_cfg.embed_dims,
        "param_dims": 11 + 3 * model_cfg.layout.num_sh, "max_gaussians": model_cfg.num_gaussians,
        "pc_range": list(model_cfg.pc_range), "shards": sorted(shards),
    }, indent=2))  # fmt: skip

    if not ray.is_initialized():
        ray.init()
    workers = cfg.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    task = ray.remote(num_cpus=0 if cfg.num_gpus else 1, num_gpus=cfg.num_gpus, max_retries=2)(export_shard)
    state_ref = ray.put(state)
    todo = [name for name in shards if not (queries / name / "zarr.json").exists()]
    results = {name: _existing_summary(queries / name) for name in shards if name not in todo}
    pending: dict = {}
    while todo or pending:
        while todo and len(pending) < workers:
            name = todo.pop(0)
            pending[task.remote(state_ref, model_cfg, str(dataset_dir), name, shards[name], str(queries / name), cfg,
                                input_size)] = name  # fmt: skip
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            name = pending.pop(ref)
            try:
                results[name] = ray.get(ref)
            except Exception as e:
                raise RuntimeError(f"export: shard {name} failed: {e}") from e
            progress(f"export: {name}: {results[name]['samples']} samples, "
                     f"{results[name]['kept_mean']:.0f} Gaussians kept on average")  # fmt: skip
    samples = sum(r["samples"] for r in results.values())
    kept_mean = sum(r["kept_mean"] * r["samples"] for r in results.values()) / max(1, samples)
    return {"samples": samples, "shards": len(shards), "views": 1 + cfg.flip_views, "alpha_thresh": cfg.alpha_thresh,
            "kept_mean": round(kept_mean, 2), "kept_min": min((r["kept_min"] for r in results.values()), default=0),
            "kept_max": max((r["kept_max"] for r in results.values()), default=0),
            "max_gaussians": model_cfg.num_gaussians, "seconds": round(time.perf_counter() - start, 3)}  # fmt: skip


def _existing_summary(path: Path) -> dict:
    counts = zarr.open_group(str(path), mode="r")["count"][...].astype(np.float64)
    return {"samples": counts.shape[0], "kept_mean": float(counts.mean()), "kept_min": int(counts.min()),
            "kept_max": int(counts.max())}  # fmt: skip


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

    def _group(self, shard: str):
        if shard not in self._groups:
            path = self.root / QUERIES_DIR / shard
            if not path.exists():
                raise KeyError(f"{self.root}: no exported queries for shard {shard} (was the export run on this "
                               f"dataset?)")  # fmt: skip
            self._groups[shard] = zarr.open_group(str(path), mode="r")
        return self._groups[shard]

    def __getstate__(self):  # opened stores stay in their process (DataLoader workers, Ray)
        return {**self.__dict__, "_groups": {}}

    def sample(self, shard: str, row: int, flipped: bool = False, token: str | None = None) -> dict:
        """{"means" (n, 3), "scales", "quats", "opacities" (n,), "colors" (n, C), "feats" (n, D), "index"}, numpy;
        `token`, when given, is checked against the store's (the alignment with the shard)."""
        g = self._group(shard)
        if token is not None and g.attrs["tokens"][row] != token:
            raise ValueError(f"{self.root}/{QUERIES_DIR}/{shard} row {row}: token {g.attrs['tokens'][row]}, the "
                             f"dataset has {token}: the export is of another dataset")  # fmt: skip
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
            m = torch.from_numpy(np.asarray(s["means"], np.float32))
            feats[i, :n] = torch.from_numpy(np.asarray(s["feats"], np.float32))
            params[i, :n] = gaussian_params(m, torch.from_numpy(s["scales"]), torch.from_numpy(s["quats"]),
                                            torch.from_numpy(s["opacities"]), torch.from_numpy(s["colors"]),
                                            self.pc_range)  # fmt: skip
            means[i, :n], mask[i, :n] = m, True
        return PretrainedQueries(feats=feats, params=params, means=means, mask=mask)

