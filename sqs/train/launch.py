"""The Ray Train launcher that every training stage runs its loop under (sqs/train/loop.py `fit`,
sqs/train/pretrain.py).

    state, summary = launch(worker, loop_config, out, scaling_config=..., storage_path=..., name=...)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

from sqs.train.checkpoint import read_checkpoint
from sqs.train.nonfinite import check_finite_weights
from sqs.train.run_log import PREVIEWS, copy_logs


def launch(worker: Callable[[dict], dict | None], loop_config: dict, out: str | Path, *, scaling_config,
           storage_path: str, storage_filesystem=None, failure_config=None, name: str,
           threads: int | None = None) -> tuple[dict, dict]:  # fmt: skip
    """Run `worker` under a TorchTrainer with `loop_config` plus "log_dir" (rank 0's live folder, `out`) and
    "threads" (torch threads per worker; default: the worker's CPUs on CPU, at least 1). Copies the final
    checkpoint's metrics.jsonl and previews/ into the local folder `out` (dropping an empty previews/).

    storage_path (in storage_filesystem) keeps Ray Train's checkpoints: the same storage_path and name resume
    from the last one. Returns (the final checkpoint's state: model, step, metrics; rank 0's summary with
    checkpoint_step)."""
    from ray.train import CheckpointConfig, RunConfig
    from ray.train.torch import TorchTrainer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if threads is None and not scaling_config.use_gpu:
        threads = max(1, int((scaling_config.resources_per_worker or {}).get("CPU", 1)))
    run_config = RunConfig(name=name, storage_path=storage_path, storage_filesystem=storage_filesystem,
                           failure_config=failure_config, checkpoint_config=CheckpointConfig(num_to_keep=2))
    trainer = TorchTrainer(worker, scaling_config=scaling_config, run_config=run_config,
                           train_loop_config={**loop_config, "log_dir": str(out.resolve()), "threads": threads})
    result = trainer.fit()
    if result.checkpoint is None:
        raise RuntimeError(f"{name}: Ray Train run in {storage_path} finished without a checkpoint")
    with result.checkpoint.as_directory() as folder:
        state = read_checkpoint(folder)
        check_finite_weights(state["model"], f"{name}: the final checkpoint")
        copy_logs(folder, out)
    with contextlib.suppress(OSError):  # fine-tuning writes no previews: leave no empty folder
        (out / PREVIEWS).rmdir()
    summary = result.return_value or dict(state["metrics"], steps=state["step"])
    return state, dict(summary, checkpoint_step=state["step"])
