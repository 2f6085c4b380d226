"""Training checkpoints: one folder, handed to Ray Train as a `Checkpoint` (or kept anywhere else).

    save_and_report(env, run_log, model, optimizer, schedule, step, seed, metrics)   # a loop's checkpoint step
    step, metrics = resume(env, model, optimizer, run_log)                           # (0, {}) on a fresh start

    <folder>/state.pt       model, optimiser, schedule, step, seed, last metrics
    <folder>/metrics.jsonl  the run's metric lines up to this step (sqs/train/run_log.py copies them in)
    <folder>/previews/      the render previews so far (likewise)

`state.pt` holds plain data only, tensors, numbers, strings, lists and dicts, so it loads with
`torch.load(..., weights_only=True)`: a checkpoint from elsewhere cannot run code when it is opened.

There is no generator state in it on purpose: the training loop reseeds torch at every step from
(seed, rank, step) (`step_seed`), so step and seed are the whole of the RNG's state. That makes a resumed run
draw exactly what an uninterrupted one draws, on any number of workers, without gathering each rank's
generator into rank 0's file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sqs.train.nonfinite import check_finite_weights
from sqs.train.optim import Schedule
from sqs.train.run_log import RunLog
from sqs.train.worker_env import WorkerEnv

STATE = "state.pt"
FORMAT = 1  # bump when the layout of state.pt changes


def step_seed(seed: int, rank: int, step: int) -> int:
    """The torch seed of one rank's step: independent streams for every (seed, rank, step)."""
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, dtype=np.uint64)[0] >> 1)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (or the model itself)."""
    return getattr(model, "module", model)


def save_checkpoint(folder: str | os.PathLike, model: nn.Module, optimizer: torch.optim.Optimizer,
                    schedule: Schedule, step: int, seed: int, metrics: dict | None = None) -> Path:  # fmt: skip
    """Write `state.pt` into `folder` (created if needed). `step` counts the updates done; `metrics` is a flat
    dict of numbers (the last logged step's). Returns the file's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {
        "format": FORMAT,
        "model": {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "schedule": schedule.to_dict(),
        "step": int(step),
        "seed": int(seed),
        "metrics": {k: v for k, v in (metrics or {}).items() if isinstance(v, (int, float, str)) or v is None},
    }
    path = folder / STATE
    torch.save(state, path)
    return path


def read_checkpoint(folder: str | os.PathLike) -> dict:
    """`state.pt` of a checkpoint folder, loaded on the CPU with weights_only=True."""
    path = Path(folder) / STATE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a training checkpoint (no {STATE})")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("format") != FORMAT:
        raise ValueError(f"{path}: checkpoint format {state.get('format')!r}, this code reads {FORMAT}")
    return state


def load_checkpoint(folder: str | os.PathLike, model: nn.Module,
                    optimizer: torch.optim.Optimizer | None = None) -> dict:  # fmt: skip
    """Restore model (strictly) and optimiser from a checkpoint folder; returns its state (step, seed, schedule,
    metrics). The optimiser's tensors follow its parameters' device."""
    state = read_checkpoint(folder)
    unwrap(model).load_state_dict(state["model"])
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    return state


def resume(env: WorkerEnv, model: nn.Module, optimizer, run_log: RunLog | None) -> tuple[int, dict]:
    """(step, last metrics) of the checkpoint Ray Train handed this attempt, restored into the model, the
    optimiser and rank 0's run log; (0, {}) on a fresh start."""
    if not env.checkpoint:
        return 0, {}
    state = load_checkpoint(env.checkpoint, model, optimizer)
    if run_log:
        run_log.restore(env.checkpoint)
    return state["step"], state["metrics"]


def save_and_report(env: WorkerEnv, run_log: RunLog | None, model: nn.Module, optimizer, schedule, step: int,
                    seed: int, metrics: dict) -> None:  # fmt: skip
    """Rank 0 saves a checkpoint (with the run log's copies) into a temporary folder; every rank reports
    `metrics` to Ray Train, rank 0 with the folder."""
    with tempfile.TemporaryDirectory(prefix="sqs-ckpt-") as folder:
        if env.rank == 0:
            check_finite_weights(unwrap(model).state_dict(), f"checkpoint at step {step}")
            save_checkpoint(folder, model, optimizer, schedule, step, seed, metrics)
            if run_log:
                run_log.store(folder)
        env.report(metrics, folder if env.rank == 0 else None)
