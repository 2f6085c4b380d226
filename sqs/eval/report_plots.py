"""The report's figures as PNG files: pre-training curves and the data-efficiency curve (matplotlib, Agg).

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


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
