"""The stage functions, and STAGES: the one explicit map from the `kind` names pipeline files use to them.

A stage is `def NAME(ctx: StageContext, p: NameParams, <inputs>) -> dict`. `NameParams` is a plain dataclass:
its fields are the parameters a pipeline file may set (unknown keys are errors), its defaults fill the rest, and
the resolved values are part of the stage's cache key. Each input is a parameter annotated with the class that
owns its producer's folder layout (sqs/pipeline/outputs.py), checked against the pipeline file when it is loaded
(sqs/pipeline/signature.py). The function writes its outputs under `ctx.out` and returns JSON-able metrics.
Adding a stage is one function here and one entry in STAGES, then a table in a pipeline file.

Heavy imports stay inside the functions, so that reading a pipeline (and `sqs --help`, `sqs status`) stays
fast and does not import torch. The training stages' parameter classes live in torch-free `*_config` modules
beside their loops (sqs/train/, sqs/infer/); tests/test_configs.py holds them to that.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import DEVICE, INCREASING, NON_NEGATIVE, POSITIVE, OneOf, Range
from sqs.infer.export_config import ExportConfig
from sqs.pipeline.context import StageContext
from sqs.pipeline.outputs import (Dataset, DetectionModel, Evaluation, Export, OccupancyModel, Pretrained,
                                  SynthOutput)
from sqs.train.finetune_detection_config import DetectionFinetuneConfig
from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig as FinetuneConfig
from sqs.train.pretrain_config import PretrainConfig


@dataclass
class SynthParams:
    scenes: Annotated[int, POSITIVE] = 2
    samples_per_scene: Annotated[int, POSITIVE] = 4
    seed: Annotated[int, NON_NEGATIVE] = 0
    image_size: Annotated[tuple[int, int], POSITIVE] = (900, 1600)  # (H, W) of the generated camera images
    sweeps: bool = False  # also 12 Hz camera sweeps between the keyframes (about 6x the rendering)
    val_scenes: Annotated[int, POSITIVE] = 1  # the last scenes, the val split
    # The world preset (sqs/data/synthetic/worlds.py): "classic", the world docs/results.md was measured on, or
    # "varied", a street drawn per scene with surface occupancy labels.
    world: Annotated[str, OneOf(("classic", "varied"))] = "classic"


def synth(ctx: StageContext, p: SynthParams) -> dict:
    """Procedural scenes in the nuScenes layout (with SurroundOcc occupancy) under `out/nuscenes/`."""
    from sqs.data.synthetic import write_dataset

    version = ctx.card.version if ctx.card is not None and ctx.card.version else "v1.0-mini"
    return write_dataset(ctx.out / SynthOutput.DIR, scenes=p.scenes, samples_per_scene=p.samples_per_scene,
                         seed=p.seed, image_size=tuple(p.image_size), version=version, sweeps=p.sweeps,
                         val_scenes=p.val_scenes, world=p.world)


@dataclass
class IngestParams:
    # (H, W) of the shard images after resize/crop; at most sqs/data/images.py's MAX_SIDE a side, the largest decoded
    image_size: Annotated[tuple[int, int], Range(gt=0, le=16384)] = (256, 704)
    shard_size: Annotated[int, POSITIVE] = 32  # samples per zarr shard
    depth_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (1.0, 50.0)  # metres kept from the LiDAR
    strict: bool = False  # fail the stage if any input was quarantined
    workers: Annotated[int, NON_NEGATIVE] = 0  # shard tasks in flight; 0: one per CPU of the cluster
    # Shard images: "jpeg" (compact, docs/storage.md) or "lossless". The stage keeps lossless by default so that
    # the demo's recorded results (docs/results.md) stand; the nuScenes pipelines should set "jpeg".
    image_codec: Annotated[str, OneOf(("jpeg", "lossless"))] = "lossless"
    jpeg_quality: Annotated[int, Range(ge=1, le=100)] = 90  # re-encoded JPEGs (sqs/data/image_codec.py DEFAULT_QUALITY)
    sweeps: bool = False  # every camera frame once, in per-scene frame stores (sqs/data/frame_store.py)


def ingest(ctx: StageContext, p: IngestParams, synth: SynthOutput | None = None) -> dict:
    """The dataset card's data -> zarr shards with LiDAR depth under `out/dataset/` (see sqs.data.ingest).

    A synthetic card reads the `synth` input. Run this stage's own task with `resources = { num_cpus = 0 }`: it
    only reads the tables and waits on its shard tasks (one CPU each), so a CPU held by it is a core no shard
    can use. The shards are written into the key's work folder, which outlives a failed or killed attempt, and
    moved into the output at the end: a rerun writes only the shards still missing.
    """
    from sqs.data.ingest import ingest as ingest_dataset

    card = ctx.card
    if card is None:
        raise ValueError(f"stage {ctx.node.id}: the pipeline names no dataset card (top-level `dataset = ...`)")
    if card.format == "synthetic":
        if synth is None:
            raise ValueError(f"stage {ctx.node.id}: a synthetic dataset card needs the synth stage as an input")
        source, fmt, occupancy = synth.nuscenes(), "nuscenes", synth.occupancy()
    elif card.format in ("nuscenes", "mmdet3d", "mcap"):
        if not card.root:
            raise ValueError(f"{ctx.card_path}: root is empty; the ingest stage reads the dataset from it")
        source, fmt, occupancy = card.root, card.format, card.occupancy_root or None
    else:
        raise ValueError(f"{ctx.card_path}: the ingest stage reads nuscenes, mmdet3d, mcap or synthetic data, "
                         f"not {card.format!r}")
    summary = ingest_dataset(source, fmt, ctx.local_work() / Dataset.DIR, image_size=tuple(p.image_size),
                             shard_size=p.shard_size, workers=p.workers or None, strict=p.strict,
                             depth_range=tuple(p.depth_range), occupancy_root=occupancy,
                             version=card.version or None, cameras=list(card.cameras), progress=ctx.log.info,
                             image_codec=p.image_codec, jpeg_quality=p.jpeg_quality, sweeps=p.sweeps,
                             report=ctx.progress)
    metrics = summary.to_dict()
    metrics.pop("quarantine", None)  # the full list is in quarantine.parquet; the manifest keeps the count
    metrics.pop("out", None)  # a scratch path, meaningless once published
    ctx.publish_work()
    return metrics


def pretrain(ctx: StageContext, p: PretrainConfig, ingest: Dataset) -> dict:
    """SQS pre-training on the ingest stage's shards with Ray Train (sqs.train.pretrain), into `out/`:
    model.pt (the final weights, a plain state dict), config.json, metrics.jsonl, previews/*.png, and
    evaluation.json (evaluate_pretrained, below: the frozen network against the floors, with the gates).

    The `train` table sets the workers and `max_failures`; the stage's own task asks for no CPU (it waits on
    `fit()`). Checkpoints live in `ctx.work`, which outlives a failed attempt, so rerunning the pipeline
    resumes from the last one. Each worker finds the dataset on its own machine (downloaded there when the
    run root is remote). Returns the final step's metrics and the median samples/s.
    """
    from sqs.pipeline.resources import TrainResources
    from sqs.train.pretrain import fit

    train = ctx.train or TrainResources()
    data = ingest.folder  # called on each worker's machine
    summary = fit(p, data, ctx.out, scaling_config=train.scaling_config(), failure_config=train.failure_config(),
                  storage_path=ctx.work, storage_filesystem=ctx.store.fs, progress=ctx.progress)
    ctx.log.info("pretrain: step %s, loss %s, PSNR %s dB, %s samples/s", summary.get("step"), summary.get("loss"),
                 summary.get("psnr"), summary.get("samples_per_s"))
    return summary | {"evaluation": evaluate_pretrained(ctx, p, ingest)}


def evaluate_pretrained(ctx: StageContext, p: PretrainConfig, ingest: Dataset) -> dict:
    """The frozen network against the image-blind floors, and where its Gaussians are (sqs.infer.evaluate_pretrain)
    on the held-out split, or on the train split where there is none; written to `out/evaluation.json` too."""
    import json

    import pyarrow.parquet as pq

    from sqs.infer.evaluate_pretrain import evaluate_pretrain

    splits = set(pq.read_table(ingest.root() / "samples.parquet", columns=["split"])["split"].to_pylist())
    split = "val" if "val" in splits else p.split
    evaluation = evaluate_pretrain(ctx.out, ingest.root(), p.loss_config(), seed=p.seed, split=split,
                                   progress=ctx.log.info)  # fmt: skip
    (ctx.out / "evaluation.json").write_text(json.dumps(evaluation, indent=1) + "\n")
    gates = ", ".join(f"{k} {v['value']:.3g} ({'pass' if v['passed'] else 'fail'})"
                      for k, v in evaluation["gates"].items() if v["value"] is not None)  # fmt: skip
    ctx.log.info("pretrain: gates on %s: %s", split, gates)
    return evaluation


def export(ctx: StageContext, p: ExportConfig, ingest: Dataset, pretrain: Pretrained) -> dict:
    """The frozen pre-trained model's Gaussian queries for every sample of the ingest stage's shards, one zarr
    store per shard under `out/queries/`, plus `out/backbone.pt` and `out/config.json` (sqs.infer.export).

    One Ray task per shard (one CPU, or `num_gpus`); run the stage's own task with `resources = { num_cpus = 0 }`
    as for ingest. The stores are written into the key's work folder, where those already written are kept, so
    a rerun after a failure or a kill resumes shard by shard; everything moves into the output at the end.
    """
    from sqs.infer.export import export as export_queries

    summary = export_queries(pretrain.dir(), ingest.root(), ctx.local_work(), p, progress=ctx.log.info,
                             report=ctx.progress)
    ctx.publish_work()
    return summary


def finetune_occupancy(ctx: StageContext, p: FinetuneConfig, ingest: Dataset, export: Export | None = None,
                       pretrain: Pretrained | None = None) -> dict:
    """GaussianFormer-style occupancy fine-tuning with Ray Train (sqs.train.finetune_occupancy), into `out/`:
    model.pt, config.json, metrics.jsonl, labelled_samples.json.

    The mode (scratch | backbone | queries | sqs) is the `mode` parameter, or else the branch's variant label,
    so `variants = ["scratch", "backbone", "queries", "sqs"]` gives the paper's Table 3 rows as parallel branches.
    Inputs: the ingest stage, and an export stage for every mode but scratch (the backbone weights, the queries).
    A `pretrain` input is not read: it puts the branch on one pre-training variant, which its export follows
    (pipelines/ablation.toml). Checkpoints live in `ctx.work`, so a rerun resumes, as for pretrain.
    """
    import dataclasses

    from sqs.pipeline.resources import TrainResources
    from sqs.train.finetune_occupancy import OCCUPANCY
    from sqs.train.loop import fit

    cfg = p if p.mode else dataclasses.replace(p, mode=ctx.variant or "")
    train = ctx.train or TrainResources()
    data = ingest.folder  # called on each worker's machine
    export_dir = export.folder if export is not None else None
    summary = fit(OCCUPANCY, cfg, data, export_dir, ctx.out, scaling_config=train.scaling_config(),
                  failure_config=train.failure_config(), storage_path=ctx.work, storage_filesystem=ctx.store.fs,
                  progress=ctx.progress)
    ctx.log.info("finetune_occupancy[%s]: step %s, loss %s, batch IoU %s", cfg.mode, summary.get("step"),
                 summary.get("loss"), summary.get("batch_iou"))
    return dict(summary, mode=cfg.mode)


@dataclass
class EvaluateOccupancyParams:
    split: str = "val"  # the samples.parquet split evaluated ("" = every sample)
    max_samples: Annotated[int, NON_NEGATIVE] = 0  # 0 = all of the split; n = its first n (a quick look)
    # "" = CUDA when available, else CPU; give the task a GPU with resources = { num_gpus = 1 }
    device: Annotated[str, DEVICE] = ""


def evaluate_occupancy(ctx: StageContext, p: EvaluateOccupancyParams, ingest: Dataset,
                       finetune_occupancy: OccupancyModel, export: Export | None = None) -> dict:
    """Geometric IoU and mIoU (SurroundOcc / GaussianFormer definitions, sqs.eval.occupancy_metric) of the upstream
    finetune_occupancy model on `split`: the numbers go into the manifest, the per-class table into
    `out/per_class.csv`. Needs the export input when the model uses the query interaction.

    `floors` holds what predictors that never look at the cameras score on the same samples
    (sqs.eval.occupancy_floors): the per-voxel frequency prior and the ground layer alone, both counted over
    the training samples whose labels the fine-tuning saw (its labelled_samples.json: the label fraction's
    share of its training split)."""
    import json
    import math

    from sqs.eval.occupancy_floors import dataset_floors
    from sqs.infer.evaluate_occupancy import evaluate
    from sqs.train.labels import SUBSET

    data = ingest.root()
    metric = evaluate(finetune_occupancy.dir(), data,
                      export.dir() if export is not None else None, p.split or None, p.device or None, p.max_samples)
    metric.write_csv(ctx.out / "per_class.csv")
    result = metric.compute()
    clean = lambda v: None if isinstance(v, float) and math.isnan(v) else v  # noqa: E731  (manifests are strict JSON)
    ctx.log.info("evaluate_occupancy: IoU %.2f, mIoU %.2f over %d samples", result["iou"], result["miou"],
                 metric.samples)
    labelled = finetune_occupancy.dir() / SUBSET
    if not labelled.is_file():
        raise FileNotFoundError(f"stage {ctx.node.id}: {labelled} is missing; the occupancy floors are counted "
                                f"over the samples it lists (rerun the finetune_occupancy stage to write it)")
    floors = dataset_floors(data, json.loads(labelled.read_text())["tokens"], p.split or None, p.max_samples)
    ctx.log.info("evaluate_occupancy: floors: frequency prior IoU %.2f, mIoU %.2f; ground only IoU %.2f, "
                 "mIoU %.2f", floors["frequency_prior"]["iou"], floors["frequency_prior"]["miou"],
                 floors["ground_only"]["iou"], floors["ground_only"]["miou"])
    floors = {name: {k: clean(v) for k, v in value.items()} if isinstance(value, dict) else value
              for name, value in floors.items()}
    return {"iou": result["iou"], "miou": result["miou"], "miou_present": clean(result["miou_present"]),
            "per_class": result["per_class"], "absent": result["absent"], "samples": metric.samples, "split": p.split,
            "floors": floors}


def finetune_detection(ctx: StageContext, p: DetectionFinetuneConfig, ingest: Dataset,
                       export: Export | None = None) -> dict:
    """SparseBEV-style detection fine-tuning with Ray Train (sqs.train.finetune_detection), into `out/`:
    model.pt, config.json, metrics.jsonl, labelled_samples.json.

    The mode (scratch | backbone | queries | sqs) is the `mode` parameter, or else the branch's label, so
    `variants = ["scratch", "sqs"]` gives the paper's Table 2 rows as parallel branches. Inputs: the ingest stage,
    and the export stage for every variant but scratch (the pre-trained backbone, the Gaussian queries). `split` is
    a dataset card role ("train") or a split name. Checkpoints live in `ctx.work`, so a rerun resumes.
    """
    import dataclasses

    from sqs.pipeline.resources import TrainResources
    from sqs.train.finetune_detection import DETECTION
    from sqs.train.loop import fit

    cfg = dataclasses.replace(p, mode=p.mode or ctx.variant or "scratch", split=_split_name(ctx, p.split))
    train = ctx.train or TrainResources()
    data = ingest.folder  # called on each worker's machine
    export_dir = export.folder if export is not None else None
    summary = fit(DETECTION, cfg, data, export_dir, ctx.out, scaling_config=train.scaling_config(),
                  failure_config=train.failure_config(), storage_path=ctx.work, storage_filesystem=ctx.store.fs,
                  progress=ctx.progress)
    ctx.log.info("finetune_detection[%s]: step %s, loss %s, %s samples/s", cfg.mode, summary.get("step"),
                 summary.get("loss"), summary.get("samples_per_s"))
    return dict(summary, variant=cfg.mode)


@dataclass
class EvaluateDetectionParams:
    split: str = "val"  # a dataset card role ("val") or a samples.parquet split name; "" = every sample
    max_samples: Annotated[int, NON_NEGATIVE] = 0  # 0 = all of the split; n = its first n (a quick look)
    batch_size: Annotated[int, POSITIVE] = 1
    # "" = CUDA when available, else CPU; give the task a GPU with resources = { num_gpus = 1 }
    device: Annotated[str, DEVICE] = ""


def evaluate_detection(ctx: StageContext, p: EvaluateDetectionParams, ingest: Dataset,
                       finetune_detection: DetectionModel, export: Export | None = None,
                       synth: SynthOutput | None = None) -> dict:
    """The nuScenes detection metrics (sqs.eval.detection) of the upstream finetune_detection model on `split`,
    into `out/`: results_nusc.json (a nuScenes results JSON in the global frame, for the official devkit too),
    metrics.json (all of it, per class and threshold), per_class.csv. Returns NDS, mAP, the five mTP errors and
    each class's AP.

    Inputs: the ingest and finetune_detection stages, the export stage when the model uses the query interaction,
    and (for synthetic data) the synth stage: ground-truth attributes and radar counts come from the nuScenes
    tables (the synth output, or a nuscenes card's root); without tables AAE cannot be measured.

    `floors` holds what detectors that never look at the cameras score on the same samples
    (sqs.eval.detection_floors): predicting nothing, and each class's mean box over the samples whose labels the
    fine-tuning saw (its labelled_samples.json).
    """
    import json

    import torch

    from sqs.eval.detection import evaluate, load_ground_truth, read_annotation_extras, to_jsonable, write_csv
    from sqs.eval.detection_floors import floors as detection_floors
    from sqs.eval.nuscenes_json import write_results
    from sqs.infer.predict_detection import predict
    from sqs.train.finetune_detection import load_trained
    from sqs.train.labels import SUBSET

    model, config = load_trained(finetune_detection.dir())
    data = ingest.root()
    export_dir = export.dir() if export is not None and model.cfg.interaction.enabled else None
    device = p.device or ("cuda" if torch.cuda.is_available() else "cpu")
    split = _split_name(ctx, p.split)
    results = predict(model, data, split or None, export_dir, p.batch_size, device, p.max_samples)
    write_results(ctx.out / "results_nusc.json", results)
    tables = _nuscenes_tables(ctx, synth)
    if tables is None:
        ctx.log.warning("evaluate_detection: no nuScenes tables behind this dataset: GT attributes unknown, AAE is 1")
    gt = load_ground_truth(data, tokens=list(results), annotations=read_annotation_extras(*tables) if tables else None)
    metrics = evaluate(results, gt)
    (ctx.out / "metrics.json").write_text(json.dumps(to_jsonable(metrics), indent=2))
    labelled = finetune_detection.dir() / SUBSET
    if not labelled.is_file():
        raise FileNotFoundError(f"stage {ctx.node.id}: {labelled} is missing; the class-mean floor is counted over "
                                f"the samples it lists (rerun the finetune_detection stage to write it)")
    floors = detection_floors(data, json.loads(labelled.read_text())["tokens"], gt)
    ctx.log.info("evaluate_detection: floors: nothing NDS %.4f; class-mean boxes NDS %.4f, mAP %.4f",
                 floors["nothing"]["NDS"], floors["class_mean"]["NDS"], floors["class_mean"]["mAP"])
    write_csv(ctx.out / "per_class.csv", metrics)
    summary = {k: metrics[k] for k in ("NDS", "mAP", "mATE", "mASE", "mAOE", "mAVE", "mAAE", "mAP_present")}
    summary.update({f"AP_{name}": c["mAP"] for name, c in metrics["per_class"].items()})
    summary.update(samples=metrics["num_samples"], split=split, variant=config["finetune"]["mode"] or "scratch",
                   floors=floors)
    ctx.log.info("evaluate_detection: NDS %.4f, mAP %.4f over %d samples", metrics["NDS"], metrics["mAP"],
                 len(results))
    return to_jsonable(summary)


@dataclass
class ReportParams:
    title: str = ""  # the report's heading; "" = "Report of run <run id>"
    # render previews copied per pre-training run (the first, the last, evenly between)
    previews: Annotated[int, NON_NEGATIVE] = 3


def report(ctx: StageContext, p: ReportParams, **upstream: Pretrained | Evaluation) -> dict:
    """report.md and a self-contained report.html (sqs.eval.report) from the inputs' manifests and everything
    upstream of them, into `out/` and, as a copy, into the run root (`<root>/report.md`, `<root>/report.html`,
    `<root>/_report/`). Gather the branches: `inputs = ["pretrain", "evaluate_occupancy[*]",
    "evaluate_detection[*]"]` (any number of pre-trainings and evaluations); a section whose stages the pipeline
    lacks says so."""
    from sqs.eval.report import ancestry, publish_copy, write_report
    from sqs.pipeline.flowchart import lineage
    from sqs.pipeline.events import run_events

    inputs = {name: output.manifest for name, output in upstream.items()}
    events = run_events(ctx.store, ctx.run_id)
    summary = write_report(inputs, ctx.store, ctx.run_id, ctx.out, title=p.title, previews=p.previews,
                           events=events, lineage=lineage(ancestry(inputs, ctx.store), events))
    copies = publish_copy(ctx.out, ctx.store)
    ctx.log.info("report: %s (and report.html) in %s", copies[0] if copies else "report.md", ctx.store.uri)
    return dict(summary, copy=ctx.store.uri.rstrip("/") + "/report.md")


def _split_name(ctx: StageContext, split: str) -> str:
    """A dataset card role ("train", "val") -> the card's split name for it; anything else is a split name."""
    return (getattr(ctx.card, "splits", None) or {}).get(split, split)


def _nuscenes_tables(ctx: StageContext, synth: SynthOutput | None):
    """(root, version) of the nuScenes tables behind the dataset, or None (mmdet3d infos, MCAP, no card)."""
    card = ctx.card
    if card is None:
        return None
    if card.format == "synthetic":
        return (synth.nuscenes(), card.version or "v1.0-mini") if synth is not None else None
    if card.format == "nuscenes" and card.root:
        return card.root, card.version
    return None


STAGES = {
    "synth": synth,
    "ingest": ingest,
    "pretrain": pretrain,
    "export": export,
    "finetune_occupancy": finetune_occupancy,
    "evaluate_occupancy": evaluate_occupancy,
    "finetune_detection": finetune_detection,
    "evaluate_detection": evaluate_detection,
    "report": report,
}
