"""What a stage function sees: where to write, its inputs, the dataset card, its resources, a logger.

A stage function is `def NAME(ctx: StageContext, p: ParamsDataclass) -> dict`: it writes its outputs under
`ctx.out`, reads upstream outputs through `ctx.local(name)` (or streams them from `ctx.uri(name)`), and returns
JSON-able metrics, which land in its manifest.
"""

import logging
from dataclasses import dataclass
from pathlib import Path

from sqs.pipeline.cache import Store
from sqs.pipeline.graph import Node


@dataclass
class StageContext:
    node: Node
    out: Path  # an empty local folder: everything written here is the stage's output
    inputs: dict  # input name -> upstream manifest (stage, key, params, metrics, outputs, ...)
    store: Store
    card: object  # sqs.data.card.DatasetCard, or None
    card_path: str
    log: logging.Logger  # goes to this stage's log file (and the task's stderr)
    run_id: str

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

    def local(self, name: str) -> Path:
        """Upstream `name`'s outputs as a local folder (downloaded into the scratch folder if the root is remote)."""
        return self.store.local_dir(self._input(name))

    def uri(self, name: str) -> str:
        """Where upstream `name`'s outputs live in the run root (a path or a URI), for readers that stream."""
        manifest = self._input(name)
        return self.store.location(manifest["stage"], manifest["key"])

    def input_of_kind(self, kind: str) -> str:
        """The name of the one input produced by a stage of `kind` (e.g. the `synth` feeding an ingest)."""
        names = [n for n, m in self.inputs.items() if m["kind"] == kind]
        if len(names) != 1:
            raise ValueError(f"stage {self.node.id}: expected one input of kind {kind!r}, "
                             f"found {names or 'none'} among {list(self.inputs) or 'no inputs'}")
        return names[0]

    def _input(self, name: str) -> dict:
        if name not in self.inputs:
            raise KeyError(f"stage {self.node.id} has no input {name!r} (inputs: {', '.join(self.inputs) or 'none'})")
        return self.inputs[name]
