"""Mermaid flowcharts: the one writer behind `sqs graph` (sqs/pipeline/diagram.py) and the report's stage graph.

    flowchart({"ingest": ("done", "done"), "pretrain": ("stale (code)", "stale")}, [("ingest", "pretrain")])
    lineage(manifests, events)   # the graph a report's results were built from, as plain data and Mermaid text

Nothing here imports the pipeline's graph, so the report stage's code fingerprint stays its own.
"""

from __future__ import annotations

# state -> (fill, stroke) shared by both formats
COLOURS = {"done": ("#d4edda", "#28a745"), "cached": ("#d4edda", "#28a745"), "computed": ("#b8e0c2", "#1e7e34"),
           "stale": ("#fff3cd", "#d39e00"), "corrupt": ("#f8d7da", "#c82333"), "failed": ("#f8d7da", "#c82333"),
           "missing": ("#e2e3e5", "#6c757d")}


def flowchart(nodes: dict, edges: list) -> str:
    """Mermaid `flowchart LR` text. `nodes`: node id -> (label under the id, state for the colour), in
    dependency order; `edges`: (upstream id, downstream id) pairs."""
    ids = {node_id: f"n{i}" for i, node_id in enumerate(nodes)}  # mermaid ids must be plain words
    lines = ["flowchart LR"]
    lines += [f'    {ids[n]}["{n}<br/>{label}"]' for n, (label, _) in nodes.items()]
    lines += [f"    {ids[up]} --> {ids[down]}" for up, down in edges]
    for state, (fill, stroke) in COLOURS.items():
        members = [ids[n] for n, (_, s) in nodes.items() if s == state]
        if members:
            lines.append(f"    classDef {state} fill:{fill},stroke:{stroke}")
            lines.append(f"    class {','.join(members)} {state}")
    return "\n".join(lines) + "\n"


def lineage(manifests: dict, events: list) -> dict:
    """The graph a set of outputs was built from, as plain data for a report: `manifests` node id -> manifest
    (every upstream one included, upstream first), `events` the run's event log. Returns {"nodes": id -> state
    ("computed" in the run, or "cached"), "edges": [(upstream, downstream)], "mermaid": flowchart text}."""
    by_output = {(m["stage"], m["key"]): n for n, m in manifests.items()}
    run = {e["node"]: e["event"] for e in events if e.get("node") and e["event"] in ("finished", "cached")}
    runs = {e.get("run") for e in events if e["event"] == "run_started"} - {None}
    nodes, edges = {}, []
    for node_id, m in manifests.items():
        computed = run.get(node_id) == "finished" or (node_id not in run and m.get("run") in runs)
        nodes[node_id] = "computed" if computed else "cached"
        for name, key in m.get("inputs", {}).items():
            up = by_output.get((name.split("[", 1)[0], key))
            if up is not None:
                edges.append((up, node_id))
    text = flowchart({n: (state, state) for n, state in nodes.items()}, edges)
    return {"nodes": nodes, "edges": edges, "mermaid": text}
