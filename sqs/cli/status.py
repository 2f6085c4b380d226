"""`sqs status`, `sqs verify`, `sqs graph` and `sqs config`: the verbs that read a pipeline and its run root without running anything."""

import json
import sys

from sqs.cli.common import pipeline_options


def add_parsers(verbs) -> None:
    p = verbs.add_parser("status", help="done / cached / stale (why) / corrupt / missing per stage",
                         description="Show, per stage, whether its output for the current code, data, parameters "
                                     "and inputs exists and passes its manifest's file list and sizes, and why a "
                                     "stale stage is stale (code, params, input, data); a stage a run is "
                                     "computing now is running, with how far it has come (step / total, rate, "
                                     "ETA), read from the run's event log in the root.")
    pipeline_options(p, positional=True)
    p.add_argument("--json", action="store_true",
                   help="one JSON object: pipeline, root, run, and per stage its row (state, reasons, key, "
                        "seconds, location, progress: the latest progress event of a running stage)")
    p.set_defaults(func=cmd_status)

    p = verbs.add_parser("verify", help="check every published output against its manifest",
                         description="Check each stage's output for the current key against its manifest: the "
                                     "file list and sizes, and with --deep every file's SHA-256. Exit 1 naming "
                                     "each stage and file that is missing or altered.")
    pipeline_options(p, positional=True)
    p.add_argument("--deep", action="store_true", help="hash every file (reads all outputs)")
    p.set_defaults(func=cmd_verify)

    p = verbs.add_parser("graph", help="print the resolved DAG with each stage's state",
                         description="Print the pipeline's resolved stage graph (variants expanded), each node "
                                     "with its state, as Mermaid (default) or Graphviz dot.")
    pipeline_options(p, positional=True)
    p.add_argument("--format", choices=["mermaid", "dot"], default="mermaid")
    p.set_defaults(func=cmd_graph)

    p = verbs.add_parser("config", help="a stage's resolved parameters and where each came from",
                         description="Print every parameter of a stage (each branch of it) as the stage will run "
                                     "with it, and its source: the class default, the named preset, the "
                                     "pipeline file, or --set.")
    pipeline_options(p, positional=True)
    p.add_argument("stage", metavar="STAGE", help="stage name, or node id such as finetune_occupancy[sqs]")
    p.set_defaults(func=cmd_config)


def cmd_status(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.graph import load
    from sqs.pipeline.status import format_status, pipeline_status

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    run_id, rows = pipeline_status(graph, store)
    if args.json:
        print(json.dumps({"pipeline": graph.name, "root": store.uri, "run": run_id, "stages": rows}, default=str))
        return 0
    print(f"{graph.name} in {store.uri}")
    print(format_status(rows, run_id))
    return 0


def cmd_verify(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.graph import load
    from sqs.pipeline.verify import ManifestUnreadable, deep_problems, quick_problems

    graph = load(args.pipeline, args.set, stages, root=args.root)
    store = Store.from_uri(graph.root)
    check = deep_problems if args.deep else quick_problems
    bad = checked = 0
    for node in graph.nodes.values():
        try:
            manifest = store.manifest(node.stage, node.key)
        except ManifestUnreadable as e:
            checked, bad = checked + 1, bad + 1
            print(f"{node.id}: corrupt ({e})")
            continue
        if manifest is None:
            print(f"{node.id}: not computed ({store.location(node.stage, node.key)})")
            continue
        checked += 1
        problems = check(store.fs, store.path(node.stage, node.key), manifest)
        bad += bool(problems)
        where = store.location(node.stage, node.key)
        print(f"{node.id}: ok ({where})" if not problems else
              "\n".join(f"{node.id}: {where}/{problem}" for problem in problems))
    depth = "every checksum" if args.deep else "file lists and sizes"
    print(f"{graph.name}: {checked - bad} of {checked} computed stage(s) verify ({depth})"
          + (f"; {bad} corrupt: `sqs run` recomputes them" if bad else ""), file=sys.stderr)
    return 1 if bad else 0


def cmd_graph(args, stages=None) -> int:
    from sqs.pipeline.cache import Store
    from sqs.pipeline.diagram import dot, mermaid
    from sqs.pipeline.graph import load
    from sqs.pipeline.status import pipeline_status

    graph = load(args.pipeline, args.set, stages, root=args.root)
    rows = pipeline_status(graph, Store.from_uri(graph.root))[1]
    print(mermaid(graph, rows) if args.format == "mermaid" else dot(graph, rows), end="")
    return 0


def cmd_config(args, stages=None) -> int:
    import tomllib
    from pathlib import Path

    from sqs.pipeline.graph import apply_override, load

    if stages is None:
        from sqs.pipeline.stages import STAGES as stages
    graph = load(args.pipeline, args.set, stages, root=args.root)
    raw = tomllib.loads(Path(args.pipeline).read_text())
    sets = {"stages": {name: {} for name in raw.get("stages", {})}}
    for text in args.set:
        apply_override(sets, text, args.pipeline)
    for node_id in graph.select([args.stage]):
        node = graph.nodes[node_id]
        table = raw["stages"][node.stage]
        label = node.variant.get(node.stage)
        sources = [("--set", _dotted(sets["stages"][node.stage])),
                   (f"pipeline file, variant {label}", _dotted(table.get("variant", {}).get(label, {}))),
                   ("pipeline file", _dotted({k: v for k, v in table.items() if k not in ("variant", "variants")}))]
        print(f"[{node_id}]  kind {node.kind}, key {node.key}")
        for key, value in _dotted(node.params).items():
            source = next((name for name, keys in sources if key in keys), None)
            if source is None:
                preset = _from_preset(stages[node.kind], node, key)
                source = f"preset {node.params['preset']}" if preset else "default"
            print(f"  {key} = {json.dumps(value, default=str)}    ({source})")
    return 0


def _dotted(table: dict, prefix: str = "") -> dict:
    """Nested tables -> {"a.b.c": value}."""
    out = {}
    for key, value in table.items():
        if isinstance(value, dict) and value:
            out.update(_dotted(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _from_preset(fn, node, key: str) -> bool:
    """Whether the stage function's parameter class leaves `key`'s top-level field to the named preset (a None
    default, sqs.train.recipe.resolve_preset)."""
    import dataclasses

    from sqs.pipeline.graph import params_type

    cls = params_type(fn)
    if cls is None or "preset" not in node.params:
        return False
    field = next((f for f in dataclasses.fields(cls) if f.name == key.split(".")[0]), None)
    return field is not None and field.default is None
