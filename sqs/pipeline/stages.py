"""The stage functions, and STAGES: the one explicit map from the `kind` names pipeline files use to them.

A stage is `def NAME(ctx: StageContext, p: NameParams) -> dict`. `NameParams` is a plain dataclass: its fields
are the parameters a pipeline file may set (unknown keys are errors), its defaults fill the rest, and the
resolved values are part of the stage's cache key. The function writes its outputs under `ctx.out` and returns
JSON-able metrics. Adding a stage is one function here and one entry in STAGES, then a table in a pipeline file.

Heavy imports stay inside the functions, so that reading a pipeline (and `sqs --help`) stays fast. The one
exception is the training stages' parameter classes (PretrainConfig, ExportConfig, FinetuneConfig): they resolve
their presets against the model's and the loss's presets, which brings torch in when this module is imported.
"""

from dataclasses import dataclass
from functools import partial

from sqs.pipeline.context import StageContext
from sqs.train.export import ExportConfig
from sqs.train.finetune_occupancy import FinetuneConfig
from sqs.train.pretrain import PretrainConfig

# Where each stage puts its data inside its output folder (beside the executor's manifest.json).
SYNTH_DIR = "nuscenes"  # a nuScenes-layout dataset
DATASET_DIR = "dataset"  # ingest's shards/, samples.parquet, quarantine.parquet and its own manifest.json


@dataclass
class SynthParams:
    scenes: int = 2
    samples_per_scene: int = 4
    seed: int = 0
    image_size: tuple[int, int] = (900, 1600)  # (H, W) of the generated camera images


def synth(ctx: StageContext, p: SynthParams) -> dict:
    """Procedural scenes in the nuScenes layout (with SurroundOcc occupancy) under `out/nuscenes/`."""
    from sqs.data.synthetic import write_dataset

    version = ctx.card.version if ctx.card is not None and ctx.card.version else "v1.0-mini"
    return write_dataset(ctx.out / SYNTH_DIR, scenes=p.scenes, samples_per_scene=p.samples_per_scene, seed=p.seed,
                         image_size=tuple(p.image_size), version=version)


@dataclass
class IngestParams:
    image_size: tuple[int, int] = (256, 704)  # (H, W) of the shard images after resize/crop
    shard_size: int = 32  # samples per zarr shard
    depth_range: tuple[float, float] = (1.0, 50.0)  # metres kept from the LiDAR projection
    strict: bool = False  # fail the stage if any input was quarantined
    workers: int = 0  # shard tasks in flight; 0: one per CPU of the cluster


def ingest(ctx: StageContext, p: IngestParams) -> dict:
    """The dataset card's data -> zarr shards with LiDAR depth under `out/dataset/` (see sqs.data.ingest).

    A synthetic card reads the output of the `synth` stage among the inputs. Run this stage's own task with
    `resources = { num_cpus = 0 }`: it only reads the tables and waits on its shard tasks (one CPU each), so a
    CPU held by it is a core no shard can use.
    """
    from sqs.data.ingest import ingest as ingest_dataset

    card = ctx.card
    if card is None:
        raise ValueError(f"stage {ctx.node.id}: the pipeline names no dataset card (top-level `dataset = ...`)")
    if card.format == "synthetic":
        source = ctx.local(ctx.input_of_kind("synth")) / SYNTH_DIR
        fmt, occupancy = "nuscenes", source / "surroundocc" / "samples"
    elif card.format in ("nuscenes", "mmdet3d", "mcap"):
        if not card.root:
            raise ValueError(f"{ctx.card_path}: root is empty; the ingest stage reads the dataset from it")
        source, fmt, occupancy = card.root, card.format, card.occupancy_root or None
    else:
        raise ValueError(f"{ctx.card_path}: the ingest stage reads nuscenes, mmdet3d, mcap or synthetic data, "
                         f"not {card.format!r}")
    summary = ingest_dataset(source, fmt, ctx.out / DATASET_DIR, image_size=tuple(p.image_size),
                             shard_size=p.shard_size, workers=p.workers or None, strict=p.strict,
                             depth_range=tuple(p.depth_range), occupancy_root=occupancy,
                             version=card.version or None, cameras=list(card.cameras), progress=ctx.log.info)
    metrics = summary.to_dict()
    metrics.pop("quarantine", None)  # the full list is in quarantine.parquet; the manifest keeps the count
    metrics.pop("out", None)  # a scratch path, meaningless once published
    return metrics


def pretrain(ctx: StageContext, p: PretrainConfig) -> dict:
    """SQS pre-training on the ingest stage's shards with Ray Train (sqs.train.pretrain), into `out/`:
    model.pt (the final weights, a plain state dict), config.json, metrics.jsonl, previews/*.png.

    The `train` table sets the workers and `max_failures`; the stage's own task asks for no CPU (it waits on
    `fit()`). Checkpoints live in `ctx.work`, which outlives a failed attempt, so rerunning the pipeline
    resumes from the last one. Each worker finds the dataset on its own machine (downloaded there when the
    run root is remote). Returns the final step's metrics and the median samples/s.
    """
    from sqs.pipeline.resources import TrainResources
    from sqs.train.pretrain import fit

    train = ctx.train or TrainResources()
    data = partial(_input_folder, ctx.store, ctx.inputs[ctx.input_of_kind("ingest")], DATASET_DIR)
    summary = fit(p, data, ctx.out, scaling_config=train.scaling_config(), failure_config=train.failure_config(),
                  storage_path=ctx.work, storage_filesystem=ctx.store.fs)
    ctx.log.info("pretrain: step %s, loss %s, PSNR %s dB, %s samples/s", summary.get("step"), summary.get("loss"),
                 summary.get("psnr"), summary.get("samples_per_s"))
    return summary


def export(ctx: StageContext, p: ExportConfig) -> dict:
    """The frozen pre-trained model's Gaussian queries for every sample of the ingest stage's shards, one zarr
    store per shard under `out/queries/`, plus `out/backbone.pt` and `out/config.json` (sqs.train.export).

    One Ray task per shard (one CPU, or `num_gpus`); run the stage's own task with `resources = { num_cpus = 0 }`
    as for ingest. Stores already written are kept, so a rerun after a failure resumes shard by shard.
    """
    from sqs.train.export import export as export_queries

    data = ctx.local(ctx.input_of_kind("ingest")) / DATASET_DIR
    return export_queries(ctx.local(ctx.input_of_kind("pretrain")), data, ctx.out, p, progress=ctx.log.info)


def finetune_occupancy(ctx: StageContext, p: FinetuneConfig) -> dict:
    """GaussianFormer-style occupancy fine-tuning with Ray Train (sqs.train.finetune_occupancy), into `out/`:
    model.pt, config.json, metrics.jsonl, labelled_samples.json.

    The mode (scratch | backbone | queries | sqs) is the `mode` parameter, or else the branch's variant label,
    so `variants = ["scratch", "backbone", "queries", "sqs"]` gives the paper's Table 3 rows as parallel branches.
    Inputs: the ingest stage, and an export stage for every mode but scratch (the backbone weights, the queries).
    Checkpoints live in `ctx.work`, so a rerun resumes, as for pretrain.
    """
    import dataclasses

    from sqs.pipeline.resources import TrainResources
    from sqs.train.finetune_occupancy import fit

    cfg = p if p.mode else dataclasses.replace(p, mode=ctx.variant or None)
    train = ctx.train or TrainResources()
    data = partial(_input_folder, ctx.store, ctx.inputs[ctx.input_of_kind("ingest")], DATASET_DIR)
    exports = [name for name, m in ctx.inputs.items() if m["kind"] == "export"]
    export_dir = partial(_input_folder, ctx.store, ctx.inputs[exports[0]], "") if exports else None
    summary = fit(cfg, data, export_dir, ctx.out, scaling_config=train.scaling_config(),
                  failure_config=train.failure_config(), storage_path=ctx.work, storage_filesystem=ctx.store.fs)
    ctx.log.info("finetune_occupancy[%s]: step %s, loss %s, batch IoU %s", cfg.mode, summary.get("step"),
                 summary.get("loss"), summary.get("batch_iou"))
    return dict(summary, mode=cfg.mode)


@dataclass
class EvaluateOccupancyParams:
    split: str = "val"  # the samples.parquet split evaluated ("" = every sample)
    max_samples: int = 0  # 0 = all of the split; n = its first n (a quick look)
    device: str = ""  # "" = CUDA when available, else CPU; give the task a GPU with resources = { num_gpus = 1 }


def evaluate_occupancy(ctx: StageContext, p: EvaluateOccupancyParams) -> dict:
    """Geometric IoU and mIoU (SurroundOcc / GaussianFormer definitions, sqs.eval.occupancy) of the upstream
    finetune_occupancy model on `split`: the numbers go into the manifest, the per-class table into
    `out/per_class.csv`. Needs the export input when the model uses the query interaction."""
    import math

    from sqs.train.finetune_occupancy import evaluate

    data = ctx.local(ctx.input_of_kind("ingest")) / DATASET_DIR
    exports = [name for name, m in ctx.inputs.items() if m["kind"] == "export"]
    metric = evaluate(ctx.local(ctx.input_of_kind("finetune_occupancy")), data,
                      ctx.local(exports[0]) if exports else None, p.split or None, p.device or None, p.max_samples)
    metric.write_csv(ctx.out / "per_class.csv")
    result = metric.compute()
    clean = lambda v: None if isinstance(v, float) and math.isnan(v) else v  # noqa: E731  (manifests are strict JSON)
    ctx.log.info("evaluate_occupancy: IoU %.2f, mIoU %.2f over %d samples", result["iou"], result["miou"],
                 metric.samples)
    return {"iou": result["iou"], "miou": result["miou"], "miou_present": clean(result["miou_present"]),
            "per_class": result["per_class"], "samples": metric.samples, "split": p.split}


def _input_folder(store, manifest: dict, subdir: str) -> str:
    """An upstream output's `subdir` as a folder on the calling machine (what a training worker reads)."""
    return str(store.local_dir(manifest) / subdir)


STAGES = {
    "synth": synth,
    "ingest": ingest,
    "pretrain": pretrain,
    "export": export,
    "finetune_occupancy": finetune_occupancy,
    "evaluate_occupancy": evaluate_occupancy,
}
