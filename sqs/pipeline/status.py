"""Where each stage of a pipeline stands in a run root, without running anything.

- done: its output for the current key exists and the latest run of this pipeline computed it
- cached: its output for the current key exists, from an earlier run
- failed: no output for the current key, and it failed in the latest run
- stale: no output for the current key, but outputs of this node with other keys exist (its parameters, an
  upstream stage or the dataset card changed since)
- missing: never computed
"""

import json
import re

import pyarrow.fs as pafs

from sqs.pipeline.cache import RUNS, Store
from sqs.pipeline.graph import Graph


def latest_run(store: Store, name: str) -> tuple[str, list]:
    """The id and the events of the latest run of pipeline `name` in this root ("" and [] if none)."""
    sel = pafs.FileSelector(store.path(RUNS), allow_not_found=True)
    run_id = re.compile(re.escape(name) + r"-\d{8}-\d{6}-[0-9a-f]{4}$")  # executor.new_run_id's names
    runs = sorted(i.base_name for i in store.fs.get_file_info(sel)
                  if i.type == pafs.FileType.Directory and run_id.match(i.base_name))
    if not runs:
        return "", []
    path = store.run_path(runs[-1], "events.jsonl")
    if not store.exists(path):
        return runs[-1], []
    with store.fs.open_input_stream(path) as f:
        return runs[-1], [json.loads(line) for line in f.read().decode().splitlines() if line.strip()]


def pipeline_status(graph: Graph, store: Store) -> tuple[str, list]:
    """The latest run's id, and one row per node: node, state, key, seconds (of the run that computed it),
    location, other_keys."""
    run_id, events = latest_run(store, graph.name)
    failed = {e["node"] for e in events if e["event"] == "failed"}
    rows = []
    for node in graph.nodes.values():
        manifest = store.manifest(node.stage, node.key)
        row = {"node": node.id, "key": node.key, "seconds": None, "location": store.location(node.stage, node.key),
               "other_keys": []}
        if manifest is not None:
            row["state"] = "done" if manifest.get("run") == run_id else "cached"
            row["seconds"] = manifest["timings"]["seconds"]
        else:
            row["other_keys"] = [k for k in store.keys(node.stage)
                                 if (store.manifest(node.stage, k) or {}).get("node") == node.id]
            row["state"] = "failed" if node.id in failed else "stale" if row["other_keys"] else "missing"
        rows.append(row)
    return run_id, rows


def format_status(rows: list[dict], run_id: str = "") -> str:
    width = max(len(r["node"]) for r in rows)
    lines = [f"latest run: {run_id or 'none'}"]
    for r in rows:
        took = f"{r['seconds']:.1f}s" if r["seconds"] is not None else "-"
        where = r["location"] if r["state"] in ("done", "cached") else (
            "other keys: " + ", ".join(r["other_keys"]) if r["other_keys"] else "")
        lines.append(f"{r['node']:<{width}}  {r['state']:<7}  {r['key']}  {took:>8}  {where}".rstrip())
    return "\n".join(lines)
