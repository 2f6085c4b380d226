"""Export: the frozen pre-trained model's Gaussian queries for every sample, and its image encoder's weights.

SQS fine-tuning reads, per sample, what the frozen pre-training network infers from that sample's images
(paper §3.5): its last layer's Gaussians (mean, scale, rotation, opacity, colour) and their query features.
Running that network inside every fine-tuning step would cost a second forward pass per step and per variant;
it is frozen, so this stage runs it once per sample and stores the results.

Output folder:
    queries/<shard name>.zarr   one zarr v3 group per ingest shard, same name, same rows (row r = the shard's row r)
    backbone.pt                 the backbone + FPN weights (`backbone.*`, `fpn.*` keys, plain tensors)
    config.json                 the pre-trained ModelConfig, input size, α_thresh, views, widths (see
                                sqs/model/exported_queries.py `read_config`, which reads them back)

Arrays of one store (S samples, V views, K = the pre-trained model's Gaussian count, D its query width):
    count      int32   (S, V)           Gaussians kept (opacity >= α_thresh)
    index      int32   (S, V, K)        their anchor index in the pre-trained model, ascending
    means      float32 (S, V, K, 3)     metres, the sample's LiDAR frame (of that view)
    scales     float16 (S, V, K, 3)     metres
    quats      float16 (S, V, K, 4)     unit, w x y z, Σ = R S² Rᵀ
    opacities  float16 (S, V, K)
    colors     float16 (S, V, K, C)     C = 3 (RGB) or 3 x SH coefficients, coefficient-major
    feats      float16 (S, V, K, D)     the last decoder layer's query features
Padding: a sample keeps a variable number of Gaussians, so each row holds its `count` kept Gaussians first and
zeros after them (pad + count rather than CSR offsets: a row is one fixed-shape chunk, so a reader fetches one
sample with one chunk read and batches pad to the batch's largest count without re-indexing; the zero padding
costs almost nothing after zstd). Chunks: one per sample (all views).

Precision (FLOAT16_FIELDS, measured by sqs/infer/export_precision.py at the paper's density, 25,600 Gaussians in
100 x 100 x 8 m, on the query interaction's output): float16 features change the output by at most 8e-4 (RMS
1.4e-4, outputs of RMS 1); float16 scales, quaternions or opacities by less (at most 3e-4 each), so they are
float16 too. float16 means are not: at 50 m float16 steps by 3 cm, which changes the k-neighbour set of 4.4 % of
the task queries and the output by up to 1.4, so means stay float32. Readers get float32 either way
(sqs/model/exported_queries.py). Size at paper scale (K = 25,600, D = 128, SH degree 3), before compression and
filtering: 384 bytes per Gaussian and view, about 9.8 MB per view and sample, so the opacity filter and
`flip_views` are the levers on disk use; `bytes_per_sample` in the summary (the stage's manifest metrics) is
what the stores take on disk.

Views: view 0 is the sample as ingested; with `flip_views`, view 1 is the horizontally flipped sample
(sqs.data.dataset.flip_sample: the mirrored world through mirrored cameras), so that fine-tuning with flip
augmentation reads what the frozen model sees in the flipped images, as running it online would give. Without
it, a flipped fine-tuning sample gets view 0 mirrored (y -> -y, quaternion (w, -x, y, -z)) with unchanged
features, an approximation. Which to store is known where the fine-tunings that read the export are:
`flip_views` left unset in a pipeline is decided by the graph (sqs/pipeline/graph.py `decide_flip_views`): on
when a fine-tuning that reads the queries flips (flip_prob > 0), off when none does; an export run without a
pipeline keeps both.

Each store is written by one Ray task, sample by sample, into a temporary name and renamed into place (the
shards' rule, sqs.data.shard); a rerun skips the stores that exist, so an interrupted export resumes shard by
shard.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
import uuid
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
import zarr
from zarr.codecs import ZstdCodec

from sqs.config import as_tuples
from sqs.data.dataset import ShardDataset
from sqs.data.resize import network_inputs
from sqs.data.shard import TMP_MARK, remove_stale_temporaries
from sqs.infer.export_config import ExportConfig
from sqs.model.exported_queries import BACKBONE, CONFIG, FORMAT_VERSION, QUERIES_DIR, VIEWS
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import ModelConfig
from sqs.progress import Meter

log = logging.getLogger("sqs.infer.export")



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
    cfg = ModelConfig(**as_tuples(fields))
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




FLOAT16_FIELDS = ("scales", "quats", "opacities", "colors", "feats")  # see "Precision" in the module docstring


def _store_arrays(views: int, k: int, num_colors: int, dims: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per-sample shape and dtype of each array (see the module docstring)."""
    shapes = {"count": (views,), "index": (views, k), "means": (views, k, 3), "scales": (views, k, 3),
              "quats": (views, k, 4), "opacities": (views, k), "colors": (views, k, num_colors),
              "feats": (views, k, dims)}  # fmt: skip
    return {name: (shape, "float16" if name in FLOAT16_FIELDS else "float32" if name == "means" else "int32")
            for name, shape in shapes.items()}  # fmt: skip


def flip_views(cfg: ExportConfig) -> bool:
    """Whether to export the flipped view: cfg.flip_views, or True where no pipeline decided it (None)."""
    return True if cfg.flip_views is None else cfg.flip_views


def store_bytes(path: Path) -> int:
    """Bytes of the files under a store folder (what it takes on disk, before the file system's rounding)."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


@torch.no_grad()
def export_shard(state: dict, model_cfg: ModelConfig, dataset_dir: str, shard: str, positions: list[int],
                 out_path: str, cfg: ExportConfig, input_size) -> dict:  # fmt: skip
    """Run the frozen model over one shard's samples (all views of a sample in one batch) and write its query
    store at `out_path`, sample by sample into a temporary store that is renamed into place at the end (so a
    task never holds a whole shard's queries in memory, and a reader never sees a partial store).
    Returns {"samples", "kept_mean", "kept_min", "kept_max", "bytes" (the store's, on disk), "seconds"}."""
    start = time.perf_counter()
    device = torch.device("cuda" if cfg.num_gpus > 0 and torch.cuda.is_available() else "cpu")
    model = SQSPretrainer(model_cfg)
    model.load_state_dict(state)
    model.to(device).eval()
    views = [ShardDataset(dataset_dir)] + ([ShardDataset(dataset_dir, flip_prob=1.0)] if flip_views(cfg) else [])
    k = model_cfg.num_gaussians
    specs = _store_arrays(len(views), k, 3 * model_cfg.layout.num_sh, model_cfg.embed_dims)
    path = Path(out_path)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{uuid.uuid4().hex[:8]}")
    group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    arrays = {name: group.create_array(name, shape=(len(positions), *shape), dtype=dtype, chunks=(1, *shape),
                                       compressors=ZstdCodec(level=3), fill_value=0)
              for name, (shape, dtype) in specs.items()}  # fmt: skip
    tokens, counts = [], []
    for row, position in enumerate(positions):
        items = [dataset[position] for dataset in views]
        tokens.append(items[0]["token"])
        images = torch.stack([it["images"] for it in items]).to(device)
        intrinsics = torch.stack([it["intrinsics"] for it in items]).to(device, torch.float32)
        cam2lidar = torch.stack([it["cam2lidar"] for it in items]).to(device, torch.float32)
        size = tuple(input_size or images.shape[2:4])
        images, intrinsics = network_inputs(images, intrinsics, size)  # as in pre-training
        out = model(images, intrinsics, cam2lidar)
        g = out.gaussians
        values = {name: np.zeros(shape, dtype) for name, (shape, dtype) in specs.items()}
        for vi in range(len(views)):
            keep = (g.opacities[vi] >= cfg.alpha_thresh).nonzero().squeeze(1)
            n = keep.numel()
            values["count"][vi] = n
            for name, tensor in (("index", keep), ("means", g.means[vi, keep]), ("scales", g.scales[vi, keep]),
                                 ("quats", g.quats[vi, keep]), ("opacities", g.opacities[vi, keep]),
                                 ("colors", g.colors[vi, keep].reshape(n, -1)), ("feats", out.queries[vi, keep])):
                values[name][vi, :n] = tensor.cpu().numpy()
            counts.append(n)
        for name, array in arrays.items():
            array[row] = values[name]
    group.attrs.update({"tokens": tokens, "views": list(VIEWS[:len(views)]), "alpha_thresh": cfg.alpha_thresh,
                        "shard": shard, "format_version": FORMAT_VERSION, "max_gaussians": k,
                        "feature_dims": model_cfg.embed_dims})  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "consolidated metadata is not part of the v3 spec": it is still read
        zarr.consolidate_metadata(str(tmp))
    if path.exists():  # a retried task replacing a store it completed before dying
        shutil.rmtree(path)
    os.rename(tmp, path)
    return {"samples": len(positions), "kept_mean": float(np.mean(counts)), "kept_min": int(min(counts)),
            "kept_max": int(max(counts)), "bytes": store_bytes(path),
            "seconds": time.perf_counter() - start}  # fmt: skip


def export(pretrain_dir: str | Path, dataset_dir: str | Path, out: str | Path, cfg: ExportConfig,
           progress=log.info, report=None) -> dict:  # fmt: skip
    """Export every shard of `dataset_dir` (an ingest output) with the model of `pretrain_dir` into `out`.

    One Ray task per shard (num_cpus 1, or cfg.num_gpus GPUs), at most `cfg.workers` in flight; the model's
    weights travel once through the object store. Stores already complete are kept. Returns the summary
    metrics (samples, shards, views, kept Gaussians per sample: mean / min / max, of K, the stores' bytes and
    bytes per sample on disk, seconds). `report` (sqs/progress.py) is told the samples done as shards finish.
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
        "views": list(VIEWS[:1 + flip_views(cfg)]), "feature_dims": model_cfg.embed_dims,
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
    meter = Meter(sum(len(p) for p in shards.values()), report, unit="sample")
    meter.update(sum(r["samples"] for r in results.values()))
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
            meter.update(sum(r["samples"] for r in results.values()))
    samples = sum(r["samples"] for r in results.values())
    kept_mean = sum(r["kept_mean"] * r["samples"] for r in results.values()) / max(1, samples)
    stored = sum(r["bytes"] for r in results.values())
    return {"samples": samples, "shards": len(shards), "views": 1 + flip_views(cfg), "alpha_thresh": cfg.alpha_thresh,
            "kept_mean": round(kept_mean, 2), "kept_min": min((r["kept_min"] for r in results.values()), default=0),
            "kept_max": max((r["kept_max"] for r in results.values()), default=0),
            "max_gaussians": model_cfg.num_gaussians, "bytes": stored,
            "bytes_per_sample": round(stored / max(1, samples)),
            "seconds": round(time.perf_counter() - start, 3)}  # fmt: skip


def _existing_summary(path: Path) -> dict:
    counts = zarr.open_group(str(path), mode="r")["count"][...].astype(np.float64)
    return {"samples": counts.shape[0], "kept_mean": float(counts.mean()), "kept_min": int(counts.min()),
            "kept_max": int(counts.max()), "bytes": store_bytes(path)}  # fmt: skip
