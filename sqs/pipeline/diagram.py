"""The stage graph as text, each node with its state: Mermaid (Markdown renders it) or Graphviz dot.

    rows = status.pipeline_status(graph, store)[1]
    print(mermaid(graph, rows))      # `sqs graph PIPELINE.toml`

A node reads `ingest` over its state (`done`, `stale (code)`, `corrupt`, `missing`, ...) and is coloured by it.
"""

from __future__ import annotations

from sqs.pipeline.flowchart import COLOURS, flowchart
from sqs.pipeline.graph import Graph
from sqs.pipeline.status import state_label


def mermaid(graph: Graph, rows: list[dict]) -> str:
    """A `flowchart LR` with one node per graph node, labelled with its id and state."""
    by_node = {r["node"]: r for r in rows}
    nodes = {n: (state_label(by_node[n]), by_node[n]["state"]) for n in graph.nodes}
    return flowchart(nodes, [(up, node.id) for node in graph.nodes.values() for up in node.inputs.values()])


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
