"""Where a training loop runs: WorkerEnv, what a loop needs from its surroundings (by default one process
without Ray), and ray_worker_env, the WorkerEnv of a Ray Train worker.

    with ray_worker_env(config) as env:          # inside Ray Train's per-worker function
        return train(head, cfg, ..., env)        # the same loop runs without Ray: WorkerEnv()
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class WorkerEnv:
    """What a loop needs from its surroundings; the defaults are one process without Ray.

    rank, world_size: this worker among all; device: where it computes; wrap: model -> the model to train
    (DDP in Ray Train); report(metrics, checkpoint_folder or None): called by every rank at every checkpoint
    step (rank 0 passes the folder it wrote; the folder is deleted after the call); checkpoint: a checkpoint
    folder to resume from, or None.
    """

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")
    wrap: Callable[[nn.Module], nn.Module] = lambda model: model
    report: Callable[[dict, str | None], None] = lambda metrics, folder: None
    checkpoint: str | None = None


def use_device(device: torch.device | str) -> torch.device:
    """`device` as a torch.device, with the process-wide settings a training loop on it wants (set once per
    worker, by the loop): on CUDA, cudnn.benchmark."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input sizes: cuDNN times its algorithms once, then reuses
    return device


@contextlib.contextmanager
def ray_worker_env(config: dict, find_unused_parameters: bool = False) -> Iterator[WorkerEnv]:
    """The WorkerEnv of a Ray Train worker: its rank, device, DDP wrapping, reporting, and the checkpoint to
    resume from (a local folder while the context is open). config["threads"] sets torch's threads."""
    import ray.train
    import ray.train.torch

    # "Reporting training result" ignores LoggingConfig: ray-project/ray's
    # python/ray/train/v2/_internal/execution/context.py logs through logging.getLogger(__file__).
    with contextlib.suppress(Exception):
        import ray.train.v2._internal.execution.context as train_context

        logging.getLogger(train_context.__file__).setLevel(logging.WARNING)
    if config.get("threads"):
        torch.set_num_threads(config["threads"])
    context = ray.train.get_context()

    def report(metrics: dict, folder: str | None) -> None:
        ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(folder) if folder else None)

    def wrap(model: nn.Module) -> nn.Module:
        kwargs = {"find_unused_parameters": True} if find_unused_parameters else None
        return ray.train.torch.prepare_model(model, parallel_strategy_kwargs=kwargs)

    saved = ray.train.get_checkpoint()
    with saved.as_directory() if saved else contextlib.nullcontext() as folder:
        yield WorkerEnv(rank=context.get_world_rank(), world_size=context.get_world_size(),
                        device=ray.train.torch.get_device(), wrap=wrap, report=report, checkpoint=folder)  # fmt: skip
