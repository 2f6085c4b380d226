"""Rank 0's record of a run: one JSON object per logged step in `metrics.jsonl` (and the same numbers as
TensorBoard events beside it), its previews/, and their copies in every checkpoint.

    step_log = StepLog(batch_size, num_samples, resumed_from)     # every rank: each logged step's line
    run_log = RunLog(folder)                                       # rank 0
    run_log.write(step_log.record(step, lr, mean_over_ranks(values, world_size, device), seconds))

A loop copies the file and its previews into every checkpoint it saves (`RunLog.store`) and puts the
checkpoint's copies back when Ray Train restarts it from one (`RunLog.restore`), so the file holds each step
once, from the attempt that counts.
"""

from __future__ import annotations

import json
import logging
import shutil
import statistics
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from sqs.data.preview import write_png

log = logging.getLogger("sqs.train.run_log")

METRICS = "metrics.jsonl"
PREVIEWS = "previews"


def mean_over_ranks(values: dict[str, float | None], world_size: int,
                    device: torch.device) -> dict[str, float | None]:  # fmt: skip
    """Each value's mean over the ranks that have it (None = missing on this rank: a term this batch does not
    define); None where no rank has it. A NaN or infinity stays one (it is a value, logged as such). `device` is
    where the process group's collectives run (the GPU for NCCL). Every rank must call it."""
    have = torch.tensor([v is not None for v in values.values()], dtype=torch.float64)
    x = torch.tensor([0.0 if v is None else float(v) for v in values.values()], dtype=torch.float64)
    if world_size > 1:
        both = torch.stack([x, have]).to(device)
        dist.all_reduce(both)
        x, have = (both[0] / both[1].clamp_min(1)).cpu(), both[1].cpu()
    return {k: (round(float(v), 6) if n > 0 else None) for (k, v), n in zip(zip(values, x.tolist()), have.tolist())}


class StepLog:
    """The logged steps of one attempt (a fresh start or a resume from step `resumed_from`): each step's record,
    and the attempt's median samples/s without its first step, which pays for warm-up."""

    def __init__(self, batch_size: int, num_samples: int, resumed_from: int):
        self.batch_size, self.num_samples, self.resumed_from, self.speeds = batch_size, num_samples, resumed_from, []

    def record(self, step: int, lr: float, values: dict, seconds: float) -> dict:
        """The metrics line of `step` (1-based), which took `seconds`: step, epoch, lr, the values, speed."""
        speed = self.batch_size / seconds
        if step > self.resumed_from + 1:
            self.speeds.append(speed)
        return {"step": step, "epoch": round(step * self.batch_size / self.num_samples, 4), "lr": lr, **values,
                "samples_per_s": round(speed, 4), "step_s": round(seconds, 4), "resumed_from": self.resumed_from}

    def median(self) -> dict:
        """{"samples_per_s": the median} once a step counts, else {}."""
        return {"samples_per_s": round(statistics.median(self.speeds), 4)} if self.speeds else {}


class RunLog:
    """Rank 0's `metrics.jsonl` and `previews/` in a local folder, and their copies in checkpoint folders; the
    same numbers as TensorBoard event files beside metrics.jsonl when tensorboard is installed (the
    `tensorboard` extra), so `tensorboard --logdir <run root>` shows every training stage and branch of a run.

    metrics.jsonl is the record (a restart puts the checkpoint's copy back); the event files only grow, so after
    a restart they also hold the failed attempt's steps past the checkpoint."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        (self.folder / PREVIEWS).mkdir(parents=True, exist_ok=True)
        self.board = summary_writer(self.folder)

    def write(self, line: dict) -> None:
        with open(self.folder / METRICS, "a") as f:
            f.write(json.dumps(line) + "\n")
        if self.board is not None:
            for name, value in line.items():
                if name != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                    self.board.add_scalar(name, value, line["step"])
            self.board.flush()

    def preview(self, step: int, image: np.ndarray) -> None:
        """previews/step_NNNNNN.png from an (H, W, 3) uint8 RGB image."""
        write_png(self.folder / PREVIEWS / f"step_{step:06d}.png", image)

    def store(self, checkpoint: str | Path) -> None:
        """Copy metrics.jsonl and previews/ into a checkpoint folder."""
        if (self.folder / METRICS).exists():
            shutil.copy2(self.folder / METRICS, Path(checkpoint) / METRICS)
        shutil.copytree(self.folder / PREVIEWS, Path(checkpoint) / PREVIEWS, dirs_exist_ok=True)

    def restore(self, checkpoint: str | Path) -> None:
        """Put a checkpoint's metrics.jsonl (replacing lines written after it) and previews back."""
        copy_logs(checkpoint, self.folder)


_SAID_NO_TENSORBOARD = False


def summary_writer(folder: Path):
    """torch.utils.tensorboard's SummaryWriter into `folder`, or None (saying so once per process) when the
    tensorboard package is not installed."""
    global _SAID_NO_TENSORBOARD
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        if not _SAID_NO_TENSORBOARD:
            log.info("tensorboard is not installed (pip install 'sqs[tensorboard]'): metrics.jsonl only, no "
                     "TensorBoard event files")  # fmt: skip
            _SAID_NO_TENSORBOARD = True
        return None
    return SummaryWriter(log_dir=str(folder))


def copy_logs(source: str | Path, dest: str | Path) -> None:
    """metrics.jsonl and previews/ from folder `source` (a checkpoint) into `dest`, replacing metrics.jsonl."""
    source, dest = Path(source), Path(dest)
    (dest / METRICS).unlink(missing_ok=True)
    if (source / METRICS).exists():
        shutil.copy2(source / METRICS, dest / METRICS)
    if (source / PREVIEWS).is_dir():
        shutil.copytree(source / PREVIEWS, dest / PREVIEWS, dirs_exist_ok=True)
