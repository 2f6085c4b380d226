"""Where each stage of a pipeline stands in a run root, without running anything.

- done: its output for the current key exists, verifies, and the latest run of this pipeline computed it
- cached: the same, from an earlier run
- corrupt: its output for the current key exists but its files do not match the manifest's list and sizes, or
  its manifest cannot be read (`sqs verify --deep` checks every checksum); `sqs run` recomputes it
- stale (why): it would be recomputed, because of `code` (the fingerprint of the code it runs), `params`,
  `input` (an input's key, or an input rebuilt or missing since it was computed), `data` (the dataset card's
  data), or `key` (anything else in the key: variant, card fields, the key recipe). The reasons compare the
  current node with the latest manifest of the same node in the root.
- running: no output for the current key yet; the latest run started it, has not ended, and still holds its
  lock (a live heartbeat, so a killed run's stage is not shown running); with its latest `progress` event
- failed: no output for the current key, and it failed in the latest run
- missing: never computed
"""

import json
import re
import time

import pyarrow.fs as pafs

from sqs.pipeline.cache import RUNS, Store
from sqs.pipeline.events import parse_events
from sqs.pipeline.graph import Graph
from sqs.pipeline.lock import stage_lock
from sqs.pipeline.verify import ManifestUnreadable, quick_problems
from sqs.progress import describe, duration

REASONS = ("code", "params", "input", "data")


def latest_run(store: Store, name: str) -> tuple[str, list]:
    """The id and the events of the latest run of pipeline `name` in this root ("" and [] if none)."""
    sel = pafs.FileSelector(store.path(RUNS), allow_not_found=True)
    run_id = re.compile(re.escape(name) + r"-\d{8}-\d{6}-[0-9a-f]{4}$")  # executor.new_run_id's names
    runs = sorted(i.base_name for i in store.fs.get_file_info(sel)
                  if i.type == pafs.FileType.Directory and run_id.match(i.base_name))
    if not runs:
        return "", []
    # Ids order runs to the second; runs started within the same second are ordered by their first event.
    second = runs[-1].rsplit("-", 1)[0]
    tied = [(_events(store, r), r) for r in runs if r.rsplit("-", 1)[0] == second]
    events, latest = max(tied, key=lambda t: (t[0][0]["t"] if t[0] else 0, t[1]))
    return latest, events


def _events(store: Store, run_id: str) -> list:
    path = store.run_path(run_id, "events.jsonl")
    try:
        with store.fs.open_input_stream(path) as f:
            return parse_events(f.read(), store.address(path))
    except FileNotFoundError:
        return []


def pipeline_status(graph: Graph, store: Store) -> tuple[str, list]:
    """The latest run's id, and one row per node: node, state, reasons (for stale), problems (for corrupt), key,
    seconds (of the run that computed it), location, other_keys, progress (its latest progress event, while it
    runs, else None)."""
    run_id, events = latest_run(store, graph.name)
    failed = {e["node"] for e in events if e["event"] == "failed"}
    running = _running(events)
    rows, usable = [], {}  # usable: node id -> the manifest a run would serve for it
    for node in graph.nodes.values():
        row = {"node": node.id, "key": node.key, "seconds": None, "location": store.location(node.stage, node.key),
               "other_keys": [], "reasons": [], "problems": [], "progress": None}
        try:
            manifest = store.manifest(node.stage, node.key)
        except ManifestUnreadable as e:  # `sqs run` recomputes it, as any corrupt output
            row["state"], row["problems"] = "corrupt", [str(e)]
        else:
            if manifest is not None:
                _published(row, store, node, manifest, run_id, usable)
            elif node.id in running and _holds_lock(store, node, run_id):
                row["state"], row["progress"] = "running", running[node.id]
            else:
                _unpublished(row, store, graph, node, failed)
        rows.append(row)
    return run_id, rows


def _running(events: list) -> dict:
    """node -> its latest progress event ({} before the first) for the nodes a run still going has started and not
    ended; {} when the run has ended."""
    if any(e["event"] in ("run_finished", "run_failed", "run_interrupted") for e in events):
        return {}
    running = {}
    for e in events:
        if e["event"] in ("started", "progress"):
            running[e["node"]] = e if e["event"] == "progress" else running.get(e["node"], {})
        elif e["event"] in ("finished", "failed", "cached", "skipped"):
            running.pop(e.get("node"), None)
    return running


def _holds_lock(store: Store, node, run_id: str) -> bool:
    """Whether `run_id` holds `node`'s key lock with a live heartbeat: the stage is computing now."""
    lock = stage_lock(store, node.stage, node.key, run_id)
    try:
        holder = lock.holder()
    except (OSError, ValueError):
        return False
    return holder is not None and holder.get("run") == run_id and not lock.is_stale(holder)


def how_far(row: dict, now: float | None = None) -> str:
    """`45/120 2.3 s/step ETA 3m (12s ago)` for a running row; `started` before its first progress event."""
    fields = row.get("progress") or {}
    if not fields:
        return "started"
    age = (time.time() if now is None else now) - fields["t"]
    return f"{describe(fields)} ({duration(age)} ago)"


def _published(row: dict, store: Store, node, manifest: dict, run_id: str, usable: dict) -> None:
    """Fill the row of a node whose output for the current key has a manifest: done, cached, corrupt or stale."""
    row["seconds"] = manifest["timings"]["seconds"]
    row["problems"] = quick_problems(store.fs, store.path(node.stage, node.key), manifest)
    builds = {name: (usable.get(up) or {}).get("build") for name, up in node.inputs.items()}
    if row["problems"]:
        row["state"] = "corrupt"
    elif manifest.get("input_builds", {}) != builds:
        row["state"], row["reasons"] = "stale", ["input"]
    else:
        row["state"] = "done" if manifest.get("run") == run_id else "cached"
        usable[node.id] = manifest


def _unpublished(row: dict, store: Store, graph: Graph, node, failed: set) -> None:
    """Fill the row of a node with no output for the current key: failed, stale (why) or missing."""
    others = [m for m in (store.published(node.stage, k) for k in store.keys(node.stage))
              if m is not None and m.get("node") == node.id]  # an unreadable one cannot say why
    row["other_keys"] = [m["key"] for m in others]
    if node.id in failed:
        row["state"] = "failed"
    elif others:
        latest = max(others, key=lambda m: m.get("timings", {}).get("finished", 0))
        row["state"], row["reasons"] = "stale", stale_reasons(graph, node, latest)
    else:
        row["state"] = "missing"


def stale_reasons(graph: Graph, node, previous: dict) -> list[str]:
    """Why `node`'s key differs from the one `previous` (an older manifest of the same node) was computed under."""
    now = {"code": node.code, "params": node.params, "data": node.data,
           "input": {name: graph.nodes[up].key for name, up in node.inputs.items()}}
    before = {"code": previous.get("code"), "params": previous.get("params"), "data": previous.get("data", ""),
              "input": previous.get("inputs", {})}
    reasons = [r for r in REASONS if _canonical(now[r]) != _canonical(before[r])]
    return reasons or ["key"]


def state_label(row: dict) -> str:
    """`done`, `stale (code, input)`, ..."""
    return f"{row['state']} ({', '.join(row['reasons'])})" if row.get("reasons") else row["state"]


def format_status(rows: list[dict], run_id: str = "") -> str:
    width = max(len(r["node"]) for r in rows)
    labels = [state_label(r) for r in rows]
    state_width = max(7, *(len(label) for label in labels))
    lines = [f"latest run: {run_id or 'none'}"]
    for r, label in zip(rows, labels):
        took = f"{r['seconds']:.1f}s" if r["seconds"] is not None else "-"
        if r["state"] in ("done", "cached"):
            where = r["location"]
        elif r["state"] == "running":
            where = how_far(r)
        elif r["state"] == "corrupt":
            where = "; ".join(r["problems"][:3]) + (f" (+{len(r['problems']) - 3} more)" if len(r["problems"]) > 3
                                                    else "")
        else:
            where = "other keys: " + ", ".join(r["other_keys"]) if r["other_keys"] else ""
        lines.append(f"{r['node']:<{width}}  {label:<{state_width}}  {r['key']}  {took:>8}  {where}".rstrip())
    return "\n".join(lines)


def _canonical(value) -> str:
    """JSON text with tuples as lists, as manifests store them."""
    return json.dumps(value, sort_keys=True, default=str)
