"""What a stage function sees besides its parameters and its inputs: where to write, the dataset card, its
resources, a logger.

A stage function is `def NAME(ctx: StageContext, p: ParamsDataclass, <inputs>) -> dict`: it writes its outputs
under `ctx.out`, takes each upstream output as a typed parameter (outputs.py, signature.py), and returns
JSON-able metrics, which land in its manifest.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sqs.pipeline.cache import Store

BUILDS = "inputs.json"  # in a work folder: the input builds its contents were computed from


@dataclass
class StageContext:
    node: "Node"  # noqa: F821  (sqs.pipeline.graph.Node; not imported, so stage code does not import the graph)
    out: Path  # an empty local folder: everything written here is the stage's output
    input_builds: dict  # input name -> the build id of the upstream output this computation reads
    store: Store
    card: object  # sqs.data.card.DatasetCard, or None
    card_path: str
    log: logging.Logger  # goes to this stage's log file (and the task's stderr)
    run_id: str
    # How far it has come, as `progress` events in the run's log: call with done, total, unit, ... (sqs/progress.py
    # Meter does); throttled, picklable, so a stage hands it to its Ray Train workers and tasks.
    progress: Callable[..., None] | None = None

    @property
    def stage(self) -> str:
        return self.node.stage

    @property
    def variant(self) -> str:
        """This stage's own variant label ("" when it declares no variants)."""
        return self.node.variant.get(self.node.stage, "")

    @property
    def train(self):
        """Ray Train settings from the pipeline file (resources.TrainResources), or None."""
        return self.node.train

    @property
    def work(self) -> str:
        """A folder in the run root (a path in `ctx.store.fs`) that survives a failed attempt and is removed when
        the stage succeeds: give it to Ray Train as `RunConfig(storage_path=ctx.work,
        storage_filesystem=ctx.store.fs)` so that a rerun resumes from the last checkpoint."""
        return self.store.work_path(self.node.stage, self.node.key)

    def local_work(self) -> Path:
        """A local folder that survives a failed or killed attempt and is removed when the stage succeeds, for
        stages that resume piece by piece (ingest's shards, export's query stores): compute into it, then
        `publish_work()` it into `out`. What it holds is kept only while it was computed from the same input
        builds (an input recomputed under the same key empties it)."""
        folder = self.store.local_work_dir(self.node.stage, self.node.key)
        stamp = folder / BUILDS
        builds = json.dumps(self.input_builds, sort_keys=True)
        if folder.exists() and (not stamp.is_file() or stamp.read_text() != builds):
            self.log.info("stage %s: work folder %s was computed from other inputs; starting afresh",
                          self.node.id, folder)
            shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        stamp.write_text(builds)
        return folder

    def publish_work(self) -> None:
        """Move everything in `local_work()` into `out` (renames, on a local root): call it once the stage's
        work is complete."""
        folder = self.store.local_work_dir(self.node.stage, self.node.key)
        for entry in sorted(folder.iterdir()):
            if entry.name != BUILDS:
                shutil.move(str(entry), str(self.out / entry.name))
