"""The report's figures as PNG files: the stage graph, pre-training and fine-tuning curves and the
data-efficiency curve (matplotlib, Agg).

Each function takes plain numbers (already read from the stage outputs) and writes one PNG; none reads a
manifest, so the figures can be drawn from anything that has the same numbers.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display on a cluster node or in CI; must precede pyplot's import
import matplotlib.pyplot as plt  # noqa: E402

# The pre-training curves: (panel title, [(metrics.jsonl field, legend label)], y label, log scale).
CURVES = [
    ("Loss terms", [("loss", "total"), ("rgb", "RGB L1"), ("depth", "depth L1")], "loss", True),
    ("Rendered RGB", [("psnr", "PSNR")], "dB", False),
    ("Rendered depth", [("depth_abs_rel", "AbsRel")], "AbsRel on LiDAR pixels", False),
]


def pretrain_curves(runs: dict, path: Path) -> Path:
    """`runs`: label -> list of metrics.jsonl records (each with "step" and the CURVES fields). One panel per
    CURVES entry, one line per (run, field)."""
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4.2 * len(CURVES), 3.2), constrained_layout=True)
    for ax, (title, fields, ylabel, log_scale) in zip(axes, CURVES):
        for label, records in runs.items():
            for name, legend in fields:
                points = [(r["step"], r[name]) for r in records if isinstance(r.get(name), (int, float))]
                if not points:
                    continue
                steps, values = zip(*points)
                tag = legend if len(runs) == 1 else f"{label}: {legend}"
                ax.plot(steps, values, label=tag, linewidth=1.2)
        if log_scale and ax.has_data():
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.has_data():
            ax.legend(fontsize=7)
    return _save(fig, path)


def finetune_curves(panels: dict, path: Path, window: int = 10) -> Path:
    """`panels`: title -> {line label -> [(step, loss)]}. One panel per title, one line per label, each a
    running mean over `window` logged values; lines whose labels share the part before the last space (a
    branch's seeds: "sqs-100 s0", "sqs-100 s1") share a colour."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), constrained_layout=True, squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels.items()):
        colours = {}
        for label, points in lines.items():
            steps, values = zip(*points)
            smooth = [sum(values[max(0, i - window + 1):i + 1]) / len(values[max(0, i - window + 1):i + 1])
                      for i in range(len(values))]
            group = label.rsplit(" ", 1)[0]
            first = group not in colours  # one legend entry per branch, not per seed
            colour = colours.setdefault(group, f"C{len(colours) % 10}")
            ax.plot(steps, smooth, color=colour, linewidth=1.0, label=group if first else None)
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.set_ylabel("training loss")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    return _save(fig, path)


def data_efficiency(curves: dict, path: Path) -> Path:
    """`curves`: setting label -> {"fraction": [...], "iou": [...], "miou": [...]} (fractions in 0..1, metrics
    in %). IoU and mIoU against the share of labelled fine-tuning samples, one line per setting."""
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.2), constrained_layout=True)
    for ax, key, title in zip(axes, ("iou", "miou"), ("IoU", "mIoU")):
        for label, c in curves.items():
            order = sorted(range(len(c["fraction"])), key=lambda i: c["fraction"][i])
            ax.plot([100 * c["fraction"][i] for i in order], [c[key][i] for i in order], marker="o", label=label)
        ax.set_title(f"{title} vs labelled fine-tuning data")
        ax.set_xlabel("labelled samples (%)")
        ax.set_ylabel(f"{title} (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


# node state -> box colour of the stage graph (computed in the run, or a cache hit)
STATE_COLOURS = {"computed": "#b8e0c2", "cached": "#e8f4ea"}


def stage_graph(nodes: dict, edges: list, path: Path) -> Path:
    """`nodes`: node id -> state, in dependency order; `edges`: (upstream, downstream) pairs. Left to right by
    depth (the longest chain of inputs before a node), each column ordered by where its inputs stand (fewer
    crossings), one box per node coloured by its state, arrows from box edge to box edge."""
    inputs = {n: [up for up, down in edges if down == n] for n in nodes}
    depth = {}
    for node in nodes:  # dependency order: every input's depth is known first
        depth[node] = 1 + max((depth[up] for up in inputs[node] if up in depth), default=-1)
    columns, row = {}, {}
    for d in sorted(set(depth.values())):
        column = [n for n in nodes if depth[n] == d]
        column.sort(key=lambda n: sum(row[u] for u in inputs[n]) / len(inputs[n]) if inputs[n] else 0)
        row.update({n: i for i, n in enumerate(column)})
        columns[d] = column
    rows = max(len(c) for c in columns.values())
    fig, ax = plt.subplots(figsize=(2.6 * len(columns), 0.75 * rows + 0.9), constrained_layout=True)
    boxes = {}
    for d, column in columns.items():
        for i, node in enumerate(column):
            y = (len(column) - 1) / 2 - i  # each column centred
            boxes[node] = ax.text(d, y, node, ha="center", va="center", fontsize=8, family="monospace", zorder=2,
                                  bbox=dict(boxstyle="round,pad=0.4", ec="#1e7e34",
                                            fc=STATE_COLOURS.get(nodes[node], "#eee")))
    for up, down in edges:
        ax.annotate("", xy=(0, 0.5), xycoords=boxes[down], xytext=(1, 0.5), textcoords=boxes[up], zorder=1,
                    arrowprops=dict(arrowstyle="-|>", color="#999", lw=0.7, shrinkA=4, shrinkB=4))
    ax.set_xlim(-0.6, len(columns) - 0.4)
    ax.set_ylim(-rows / 2 - 0.2, rows / 2)
    ax.axis("off")
    handles = [plt.Rectangle((0, 0), 1, 1, fc=c, ec="#1e7e34") for c in STATE_COLOURS.values()]
    ax.legend(handles, ["computed in this run", "cache hit"], loc="lower left", fontsize=7, frameon=False)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
