"""The stage functions, and STAGES: the one explicit map from the `kind` names pipeline files use to them.

A stage is `def NAME(ctx: StageContext, p: NameParams) -> dict`. `NameParams` is a plain dataclass: its fields
are the parameters a pipeline file may set (unknown keys are errors), its defaults fill the rest, and the
resolved values are part of the stage's cache key. The function writes its outputs under `ctx.out` and returns
JSON-able metrics. Adding a stage is one function here and one entry in STAGES, then a table in a pipeline file.

Heavy imports stay inside the functions, so that reading a pipeline (and `sqs --help`) stays fast.
"""

from dataclasses import dataclass

from sqs.pipeline.context import StageContext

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
    elif card.format in ("nuscenes", "mmdet3d"):
        if not card.root:
            raise ValueError(f"{ctx.card_path}: root is empty; the ingest stage reads the dataset from it")
        source, fmt, occupancy = card.root, card.format, card.occupancy_root or None
    else:
        raise ValueError(f"{ctx.card_path}: the ingest stage reads nuscenes, mmdet3d or synthetic data, "
                         f"not {card.format!r}")
    summary = ingest_dataset(source, fmt, ctx.out / DATASET_DIR, image_size=tuple(p.image_size),
                             shard_size=p.shard_size, workers=p.workers or None, strict=p.strict,
                             depth_range=tuple(p.depth_range), occupancy_root=occupancy,
                             version=card.version or None, cameras=list(card.cameras), progress=ctx.log.info)
    metrics = summary.to_dict()
    metrics.pop("quarantine", None)  # the full list is in quarantine.parquet; the manifest keeps the count
    metrics.pop("out", None)  # a scratch path, meaningless once published
    return metrics


STAGES = {
    "synth": synth,
    "ingest": ingest,
}
