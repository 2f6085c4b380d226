"""The resolved stage graph as text, each node with its state: Mermaid (for Markdown, the report) or Graphviz dot.

    rows = status.pipeline_status(graph, store)[1]
    print(mermaid(graph, rows))      # `sqs graph PIPELINE.toml`; the report embeds the same text

A node reads `ingest` over its state (`done`, `stale (code)`, `corrupt`, `missing`, ...) and is coloured by it.
"""

from __future__ import annotations

from sqs.pipeline.graph import Graph
from sqs.pipeline.status import state_label

# state -> (fill, stroke) shared by both formats
COLOURS = {"done": ("#d4edda", "#28a745"), "cached": ("#d4edda", "#28a745"), "stale": ("#fff3cd", "#d39e00"),
           "corrupt": ("#f8d7da", "#c82333"), "failed": ("#f8d7da", "#c82333"), "missing": ("#e2e3e5", "#6c757d")}


def mermaid(graph: Graph, rows: list[dict]) -> str:
    """A `flowchart LR` with one node per graph node, labelled with its id and state."""
    ids = _ids(graph)
    by_node = {r["node"]: r for r in rows}
    lines = ["flowchart LR"]
    for node in graph.nodes.values():
        lines.append(f'    {ids[node.id]}["{node.id}<br/>{state_label(by_node[node.id])}"]')
    for node in graph.nodes.values():
        for up in node.inputs.values():
            lines.append(f"    {ids[up]} --> {ids[node.id]}")
    for state, (fill, stroke) in COLOURS.items():
        members = [ids[r["node"]] for r in rows if r["state"] == state]
        if members:
            lines.append(f"    classDef {state} fill:{fill},stroke:{stroke}")
            lines.append(f"    class {','.join(members)} {state}")
    return "\n".join(lines) + "\n"


def dot(graph: Graph, rows: list[dict]) -> str:
    """A Graphviz digraph, left to right, one box per graph node."""
    by_node = {r["node"]: r for r in rows}
    lines = [f'digraph "{graph.name}" {{', "    rankdir=LR;", '    node [shape=box, style="rounded,filled"];']
    for node in graph.nodes.values():
        row = by_node[node.id]
        fill, stroke = COLOURS.get(row["state"], ("#ffffff", "#000000"))
        label = f"{node.id}\\n{state_label(row)}".replace('"', '\\"')
        lines.append(f'    "{node.id}" [label="{label}", fillcolor="{fill}", color="{stroke}"];')
    for node in graph.nodes.values():
        for up in node.inputs.values():
            lines.append(f'    "{up}" -> "{node.id}";')
    return "\n".join(lines + ["}"]) + "\n"


def _ids(graph: Graph) -> dict:
    """Mermaid node ids must be plain words: n0, n1, ... in dependency order."""
    return {node_id: f"n{i}" for i, node_id in enumerate(graph.nodes)}
