"""A pipeline file resolved into the stage graph: stages checked, variants expanded into branches, keys computed.

A pipeline file (`pipelines/*.toml`) is plain data:

    name = "smoke"                          # default: the file's stem
    root = "runs/smoke"                     # default run root (a path or a URI); `--root` overrides it
    dataset = "../datasets/synthetic.toml"  # a dataset card, relative to this file (optional)

    [stages.synth]                          # one table per stage; its keys are the stage's parameters,
    scenes = 1                              # except the reserved keys below
    image_size = [90, 160]

    [stages.ingest]
    inputs = ["synth"]                      # upstream stages
    shard_size = 8
    resources = { num_cpus = 0 }            # the stage's Ray task (resources.TaskResources)

Reserved keys in a stage table: `kind` (the function in `stages.STAGES`; default: the stage's name), `inputs`,
`variants`, `variant`, `resources`, `train` (Ray Train settings for stages that train: resources.TrainResources).

Variants. `variants = ["scratch", "sqs"]` makes one branch per label: the nodes `finetune[scratch]` and
`finetune[sqs]`. `[stages.finetune.variant.sqs]` overrides parameters (and `inputs`, `resources`, `train`) for
one label. A stage downstream of a variant stage follows it, branch by branch: `evaluate` with
`inputs = ["finetune"]` becomes `evaluate[scratch]` and `evaluate[sqs]`. Two inputs that share a variant axis
are paired by label, inputs on different axes are crossed. `"finetune[sqs]"` takes one branch; `"evaluate[*]"`
gathers every branch into one node (its inputs are then named by node id, e.g. `evaluate[sqs]`).

Each node's inputs are checked against its stage function's signature here (signature.py), so a missing, extra
or wrongly kinded input is an error naming the file and the stage before anything runs. Each node's key also
hashes the fingerprint of the code its function runs and of the dataset card's data (fingerprint.py).

The default stage functions (sqs/pipeline/stages.py) are imported only by `load` and `resolve` when no
`stages` mapping is given; nothing a stage function imports imports this module.
"""

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from sqs.config import PipelineError, from_table
from sqs.data.files import read_capped
from sqs.pipeline.cache import stage_key
from sqs.pipeline.fingerprint import CodeIndex, card_fingerprint, code_fingerprint
from sqs.pipeline.resources import TaskResources, TrainResources
from sqs.pipeline.signature import bind, params_type

RESERVED = ("kind", "inputs", "variants", "variant", "resources", "train")
TOP_LEVEL = ("name", "root", "dataset", "stages")
NAME = re.compile(r"^[a-z][a-z0-9_-]*$")  # stage names and variant labels become folder names
MAX_PIPELINE_BYTES = 16 << 20  # a pipeline file is a page of TOML
REF = re.compile(r"^([a-z][a-z0-9_-]*)(?:\[([a-z0-9_*-][a-z0-9_-]*)\])?$")


@dataclass
class Node:
    """One stage instance of the resolved graph: a stage, on one branch of its variants."""

    id: str  # "ingest", "finetune[sqs]"
    stage: str  # the [stages.NAME] table it came from; its output folder is <root>/<stage>/<key>/
    kind: str  # key into the stage-function mapping
    variant: dict  # variant axis (the stage that declared it) -> label, e.g. {"finetune": "sqs"}
    inputs: dict  # input name -> upstream node id
    params: dict  # resolved parameters, defaults included
    resources: TaskResources
    train: TrainResources | None
    key: str = ""
    code: str = ""  # fingerprint of the code the stage function runs (fingerprint.py)
    data: str = ""  # fingerprint of the dataset card's data ("" without one, or for a synthetic card)


@dataclass
class Graph:
    name: str
    root: str
    nodes: dict  # node id -> Node, in dependency order
    card: object = None  # sqs.data.card.DatasetCard, or None when the pipeline names no dataset
    card_path: str = ""
    path: str = ""  # the pipeline file
    stages: dict = field(default_factory=dict)  # kind -> stage function

    def select(self, names) -> list:
        """Node ids for stage names or node ids (a stage name selects all its branches)."""
        chosen = []
        for name in names:
            hits = [n.id for n in self.nodes.values() if name in (n.id, n.stage)]
            if not hits:
                raise PipelineError(f"{self.path}: no stage {name!r} (stages: {', '.join(self.nodes)})")
            chosen += [h for h in hits if h not in chosen]
        return chosen

    def ancestors(self, ids) -> set:
        seen, todo = set(), list(ids)
        while todo:
            for up in self.nodes[todo.pop()].inputs.values():
                if up not in seen:
                    seen.add(up)
                    todo.append(up)
        return seen

    def descendants(self, ids) -> set:
        found = set(ids)
        for node in self.nodes.values():  # dependency order: one pass reaches every descendant
            if any(up in found for up in node.inputs.values()):
                found.add(node.id)
        return found - set(ids)


def load(path, overrides=(), stages=None, root: str | None = None, code: CodeIndex | None = None) -> Graph:
    """Read a pipeline file, apply `--set` overrides (`stage.key=value`), and resolve it into a Graph."""
    path = Path(path)
    try:
        raw = tomllib.loads(read_capped(path, MAX_PIPELINE_BYTES, "pipeline file").decode())
    except FileNotFoundError:
        raise PipelineError(f"{path}: no such pipeline file") from None
    except tomllib.TOMLDecodeError as e:
        raise PipelineError(f"{path}: {e}") from None
    except UnicodeDecodeError as e:
        raise PipelineError(f"{path}: not UTF-8 text (byte {e.start}: {e.object[e.start:e.start + 1]!r})") from None
    except RecursionError:  # tomllib recurses per level of nesting
        raise PipelineError(f"{path}: arrays or tables nested too deeply") from None
    except ValueError as e:  # a folder, a FIFO, a device, too large
        raise PipelineError(f"{path}: {e}") from None
    for text in overrides:
        apply_override(raw, text, str(path))
    if root is not None:
        raw["root"] = root
    return resolve(raw, str(path), stages, code)


def apply_override(raw: dict, text: str, where: str = "--set") -> None:
    """`finetune.lr=3e-4` sets a parameter, `finetune.train.num_workers=4` a key of a reserved table.
    The value is read as TOML (numbers, booleans, arrays, quoted strings); anything else is a plain string."""
    lhs, eq, value = text.partition("=")
    parts = lhs.strip().split(".")
    if not eq or len(parts) < 2 or not all(parts):
        raise PipelineError(f"--set {text!r}: expected STAGE.KEY=VALUE")
    tables = raw.get("stages", {})
    if parts[0] not in tables:
        raise PipelineError(f"--set {text!r}: {where} has no stage {parts[0]!r} (stages: {', '.join(tables)})")
    target = tables[parts[0]]
    for part in parts[1:-1]:
        target = target.setdefault(part, {})
        if not isinstance(target, dict):
            raise PipelineError(f"--set {text!r}: {'.'.join(parts[:-1])} is not a table")
    try:
        target[parts[-1]] = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        target[parts[-1]] = value


def resolve(raw: dict, where: str = "<pipeline>", stages=None, code: CodeIndex | None = None) -> Graph:
    """The Graph of a parsed pipeline file: every stage checked against its function's parameters and inputs.
    `code` fingerprints the stage functions (default: this checkout's `sqs`)."""
    if stages is None:
        from sqs.pipeline.stages import STAGES as stages
    for key in raw:
        if key not in TOP_LEVEL:
            raise PipelineError(f"{where}: unknown key {key!r} (known: {', '.join(TOP_LEVEL)})")
    name = raw.get("name") or Path(where).stem
    tables = raw.get("stages")
    if not isinstance(tables, dict) or not tables:
        raise PipelineError(f"{where}: no [stages.NAME] tables")
    card, card_path = _load_card(raw.get("dataset", ""), where)
    card_dict = dataclasses.asdict(card) if dataclasses.is_dataclass(card) else card
    data = card_fingerprint(card)

    nodes, by_stage = {}, {}
    for stage in _dependency_order(tables, where):
        nodes_of_stage = _expand(stage, tables[stage], by_stage, stages, f"{where}: stages.{stage}")
        nodes.update((node.id, node) for node in nodes_of_stage)
        by_stage[stage] = nodes_of_stage
    decide_flip_views(nodes)  # parameters that depend on downstream nodes, before any key hashes them
    for node in nodes.values():  # dependency order: an input's key exists before its reader's
        fn = stages[node.kind]
        bind(fn, {n: nodes[up].kind for n, up in node.inputs.items()}, f"{where}: stages.{node.id}")
        node.code, node.data = code_fingerprint(fn, code), data
        node.key = stage_key(node.stage, node.kind, node.params, node.variant,
                             {n: nodes[up].key for n, up in node.inputs.items()}, card_dict, node.code, data)
    return Graph(name=name, root=raw.get("root") or f"runs/{name}", nodes=nodes, card=card,
                 card_path=card_path, path=where, stages=dict(stages))


FINETUNING_KINDS = ("finetune_occupancy", "finetune_detection")


def decide_flip_views(nodes: dict) -> None:
    """Each export node whose `flip_views` is unset (None) gets it from the fine-tunings that read it: True when
    one of them reads the queries (its mode, or its branch label where the mode is empty, is queries | sqs) and
    flips (flip_prob > 0), False when none does; True when no fine-tuning in the pipeline reads it. The flipped
    view doubles the export (sqs/infer/export.py, "Views")."""
    from sqs.train.modes import uses_queries

    readers: dict = {}
    for node in nodes.values():
        for up in node.inputs.values():
            readers.setdefault(up, []).append(node)
    for node in nodes.values():
        if node.kind != "export" or node.params.get("flip_views") is not None:
            continue
        tunings = [r for r in readers.get(node.id, []) if r.kind in FINETUNING_KINDS]
        flips = any((r.params.get("flip_prob") or 0) > 0
                    and uses_queries(r.params.get("mode") or r.variant.get(r.stage, "")) for r in tunings)  # fmt: skip
        node.params = {**node.params, "flip_views": flips if tunings else True}  # own dict: branches share one


def _load_card(dataset: str, where: str):
    if not dataset:
        return None, ""
    path = (Path(where).parent / dataset).resolve()
    if not path.is_file():
        raise PipelineError(f"{where}: dataset card {dataset!r} not found (looked for {path})")
    from sqs.data.card import load_card

    try:
        return load_card(path), str(path)
    except (ValueError, OSError) as e:  # each names the card's file
        raise PipelineError(f"{where}: dataset card: {e}") from None


def _dependency_order(tables: dict, where: str) -> list:
    """Stage names, every stage after its inputs (file order otherwise); unknown inputs and cycles are errors."""
    deps = {}
    for stage, table in tables.items():
        if not NAME.match(stage):
            raise PipelineError(f"{where}: stage name {stage!r} must match {NAME.pattern}")
        if not isinstance(table, dict):
            raise PipelineError(f"{where}: stages.{stage} must be a table")
        lists = [table.get("inputs", [])] + [v.get("inputs", []) for v in (table.get("variant") or {}).values()
                                             if isinstance(v, dict)]
        if not all(isinstance(refs, list) for refs in lists):
            raise PipelineError(f"{where}: stages.{stage}.inputs must be a list of stage names")
        refs = [ref for refs in lists for ref in refs]
        deps[stage] = []
        for ref in refs:
            match = REF.match(ref) if isinstance(ref, str) else None
            if not match or match.group(1) not in tables:
                raise PipelineError(f"{where}: stages.{stage}.inputs: unknown stage {ref!r} "
                                    f"(stages: {', '.join(tables)})")
            deps[stage].append(match.group(1))
    order, state = [], {}

    def visit(stage, chain):
        if state.get(stage) == "done":
            return
        if state.get(stage) == "visiting":
            raise PipelineError(f"{where}: stages form a cycle: {' -> '.join(chain + [stage])}")
        state[stage] = "visiting"
        for up in deps[stage]:
            visit(up, chain + [stage])
        state[stage] = "done"
        order.append(stage)

    for stage in tables:
        visit(stage, [])
    return order


def _expand(stage: str, table: dict, by_stage: dict, stages, where: str) -> list:
    """The nodes of one stage: one per own variant label and per branch of the inputs it follows."""
    kind = table.get("kind", stage)
    if kind not in stages:
        raise PipelineError(f"{where}.kind: unknown stage kind {kind!r} (known: {', '.join(stages)})")
    labels = table.get("variants", [])
    overrides = table.get("variant", {})
    if not isinstance(labels, list) or not all(isinstance(v, str) and NAME.match(v) for v in labels):
        raise PipelineError(f"{where}.variants: expected a list of names matching {NAME.pattern}, got {labels!r}")
    twice = sorted({v for v in labels if labels.count(v) > 1})
    if twice:  # two branches of one label would be one node id, the second replacing the first
        raise PipelineError(f"{where}.variants: {', '.join(map(repr, twice))} given twice")
    for label in overrides:
        if label not in labels:
            raise PipelineError(f"{where}.variant.{label}: {label!r} is not in variants {labels}")
    nodes = []
    for label in labels or [None]:
        here = f"{where}.variant.{label}" if label else where
        over = overrides.get(label, {}) if label else {}
        if not isinstance(over, dict) or set(over) & {"kind", "variants", "variant"}:
            raise PipelineError(f"{here}: expected a table of parameters, inputs, resources or train")
        merged = {k: v for k, v in table.items() if k not in ("variants", "variant")} | over
        params = {k: v for k, v in merged.items() if k not in RESERVED}
        resolved = _resolve_params(stages[kind], params, here)
        resources = from_table(TaskResources, merged.get("resources", {}), f"{here}.resources")
        train = from_table(TrainResources, merged["train"], f"{here}.train") if "train" in merged else None
        own = {stage: label} if label else {}
        for variant, inputs in _branches(merged.get("inputs", []), own, by_stage, here):
            nodes.append(Node(id=_node_id(stage, variant, by_stage), stage=stage, kind=kind, variant=variant,
                              inputs=inputs, params=resolved, resources=resources, train=train))
    return nodes


def _resolve_params(fn, params: dict, where: str) -> dict:
    cls = params_type(fn)
    if cls is None:
        return dict(params)
    return dataclasses.asdict(from_table(cls, params, where))


def _branches(refs: list, own: dict, by_stage: dict, where: str) -> list:
    """(variant, inputs) pairs: the branches a stage's inputs put it on."""
    combos = [(dict(own), {})]
    for ref in refs:
        up, selector = REF.match(ref).groups()
        candidates = by_stage[up]
        if selector not in (None, "*"):
            candidates = [n for n in candidates if n.variant.get(up) == selector]
            if not candidates:
                raise PipelineError(f"{where}.inputs: {up!r} has no variant {selector!r}")
        grown = []
        for variant, inputs in combos:
            fits = [n for n in candidates if all(n.variant.get(a, l) == l for a, l in variant.items())]
            names = [n.id for n in fits] if selector == "*" else [up]
            if any(name in inputs for name in names):
                raise PipelineError(f"{where}.inputs: {ref!r} is listed twice")
            if selector == "*":
                grown.append((variant, {**inputs, **{n.id: n.id for n in fits}}))
            else:
                grown += [({**variant, **n.variant}, {**inputs, up: n.id}) for n in fits]
        combos = grown
    return combos


def _node_id(stage: str, variant: dict, by_stage: dict) -> str:
    if not variant:
        return stage
    order = list(by_stage) + [stage]  # axes in dependency order, the stage's own axis last
    return f"{stage}[{','.join(variant[a] for a in sorted(variant, key=order.index))}]"

