"""What a stage receives for each upstream output: a small class per producer that owns its folder layout.

A stage declares its inputs in its signature, one parameter per input, annotated with one of these classes:

    def finetune_occupancy(ctx, p: FinetuneConfig, ingest: Dataset, export: Export | None = None) -> dict

`signature.py` checks a pipeline file's `inputs` against these annotations when the pipeline is loaded, and
the runner builds the objects from the upstream manifests. A class reads the outputs of the stage kinds in its
`kinds` (the base class, `Output`, reads any kind). The producing stage writes through the same names
(`ctx.out / Dataset.DIR`), so a layout is spelled in one place.

An object is small and picklable (a manifest and the Store): a training stage hands its bound methods to Ray
Train workers, which then find the folder on their own machine (downloaded there when the root is remote).
"""

from __future__ import annotations

from pathlib import Path

from sqs.pipeline.cache import Store


class Output:
    """One finished upstream output: its manifest, and its files as a local folder."""

    kinds: tuple = ()  # the stage kinds whose outputs this class reads; () = any
    # Check every file's SHA-256 against the manifest before first use (Store.verified_dir): for the small
    # outputs whose damage would flow on silently (weights, exported queries); shards keep the size check.
    verify_before_use = False

    def __init__(self, manifest: dict, store: Store):
        self.manifest, self.store = manifest, store

    def __repr__(self):
        return f"{type(self).__name__}({self.manifest['node']} {self.manifest['key']})"

    @classmethod
    def reads(cls, kind: str) -> bool:
        return not cls.kinds or kind in cls.kinds

    @property
    def node(self) -> str:
        return self.manifest["node"]

    @property
    def metrics(self) -> dict:
        return self.manifest.get("metrics", {})

    def dir(self) -> Path:
        """The output folder on this machine (downloaded into the scratch folder, once, if the root is remote);
        with `verify_before_use`, CorruptOutput when a file differs from the manifest."""
        if self.verify_before_use:
            return self.store.verified_dir(self.manifest)
        return self.store.local_dir(self.manifest)

    def uri(self) -> str:
        """Where the output lives in the run root (a path or a URI), for readers that stream."""
        return self.store.location(self.manifest["stage"], self.manifest["key"])

    def folder(self) -> str:
        """`dir()` as a string: what a training worker is handed (call it on the worker's machine)."""
        return str(self.dir())


class SynthOutput(Output):
    """The synth stage's procedural dataset: a nuScenes layout (tables, samples/, SurroundOcc occupancy)."""

    kinds = ("synth",)
    DIR = "nuscenes"

    def nuscenes(self) -> Path:
        return self.dir() / self.DIR

    def occupancy(self) -> Path:
        return self.nuscenes() / "surroundocc" / "samples"


class Dataset(Output):
    """The ingest stage's dataset: `dataset/shards/*.zarr`, `samples.parquet`, `quarantine.parquet`."""

    kinds = ("ingest",)
    DIR = "dataset"

    def root(self) -> Path:
        return self.dir() / self.DIR

    def folder(self) -> str:
        return str(self.root())


class Pretrained(Output):
    """A pretrain stage's model.pt, config.json, metrics.jsonl and previews/."""

    kinds = ("pretrain",)
    verify_before_use = True


class Export(Output):
    """An export stage's Gaussian queries per shard (queries/), backbone.pt and config.json."""

    kinds = ("export",)
    verify_before_use = True


class OccupancyModel(Output):
    """A finetune_occupancy stage's model.pt, config.json, metrics.jsonl."""

    kinds = ("finetune_occupancy",)
    verify_before_use = True


class DetectionModel(Output):
    """A finetune_detection stage's model.pt, config.json, metrics.jsonl."""

    kinds = ("finetune_detection",)
    verify_before_use = True


class Evaluation(Output):
    """An evaluate_* stage's metrics (in its manifest) and per-class tables."""

    kinds = ("evaluate_occupancy", "evaluate_detection")
