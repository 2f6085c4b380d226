"""What the three training loops (pre-training, occupancy and detection fine-tuning) share: the step sampler,
the worker's surroundings, rank 0's metrics file, checkpoints with resume, and the Ray Train launcher.

    with ray_worker_env(config) as env:          # inside Ray Train's per-worker function
        return train(cfg, ..., env)              # a loop that also runs without Ray: WorkerEnv()
    state, summary = launch(worker, loop_config, out, scaling_config=..., storage_path=...)

A loop logs one JSON object per logged step into `metrics.jsonl` (RunLog), copies that file and its previews
into every checkpoint it saves, and puts the checkpoint's copies back when Ray Train restarts it from one, so
the file holds each step once, from the attempt that counts.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import statistics
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import Dataset, DistributedSampler

from sqs.data.dataset import ShardDataset
from sqs.data.preview import write_png
from sqs.train.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint, unwrap

log = logging.getLogger("sqs.train.run")

METRICS = "metrics.jsonl"
PREVIEWS = "previews"


# -- data ------------------------------------------------------------------------------------------------------


class StepBatches:
    """One rank's batches, step after step, as lists of (epoch, sample index); usable as a DataLoader's
    batch_sampler. Epoch e is DistributedSampler's (seed, e) permutation, padded to a multiple of the world
    size, and this rank's slice of it; batches run on across epoch ends. Starts at step `start_step`."""

    def __init__(self, num_samples: int, rank: int, world_size: int, per_rank: int, seed: int, start_step: int = 0):
        self.sampler = DistributedSampler(range(num_samples), num_replicas=world_size, rank=rank, shuffle=True,
                                          seed=seed, drop_last=False)  # fmt: skip
        self.per_rank, self.start = per_rank, start_step * per_rank

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        per_epoch = len(self.sampler)
        position, epoch, order = self.start, -1, []
        while True:
            batch = []
            for _ in range(self.per_rank):
                e, offset = divmod(position, per_epoch)
                if e != epoch:
                    self.sampler.set_epoch(e)
                    epoch, order = e, list(self.sampler)
                batch.append((e, order[offset]))
                position += 1
            yield batch


class EpochIndexed(Dataset):
    """A ShardDataset addressed by (epoch, index), so that a sample's flip follows its epoch even inside
    DataLoader worker processes."""

    def __init__(self, dataset: ShardDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> dict:
        epoch, index = key
        self.dataset.set_epoch(epoch)
        return self.dataset[index]


# -- the worker's surroundings ---------------------------------------------------------------------------------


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


def local(value):
    """A folder given as a path, or as a zero-argument callable that fetches it onto this machine."""
    return value() if callable(value) else value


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


# -- non-finite values -----------------------------------------------------------------------------------------


class NonFiniteError(FloatingPointError):
    """A loss term or the gradient norm of a training step was NaN or infinite, past what skip_nonfinite allows."""


class NonFiniteGuard:
    """Every step's check of its loss terms and gradient norm (after backward, before the optimiser step).

    `check` returns True when every value is finite. Otherwise the step is skipped (the caller makes no
    optimiser step) while fewer than `allowed` steps have been, and counted in `skipped`; past that it raises
    NonFiniteError naming the run, the step, the terms and the batch's sample tokens. With several workers the
    ranks agree (one all-reduce of a flag), so all of them skip or fail the same step.
    """

    def __init__(self, where: str, allowed: int, world_size: int = 1, device: torch.device | None = None):
        self.where, self.allowed, self.world_size, self.device = where, allowed, world_size, device
        self.skipped = 0

    def check(self, step: int, terms: dict, grad_norm: Tensor, tokens: list[str]) -> bool:
        """step: completed updates before this one (reported 1-based); terms: name -> scalar tensor or None
        (undefined this batch, not checked)."""
        named = {k: v for k, v in terms.items() if v is not None}
        values = torch.stack([v.detach().float().reshape(()) for v in named.values()]
                             + [grad_norm.detach().float().reshape(()).to(next(iter(named.values())).device)])
        bad = ~torch.isfinite(values)
        flag = bad.any().to(torch.int32).reshape(1)
        if self.world_size > 1:
            flag = flag.to(self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if not int(flag.item()):
            return True
        names = list(named) + ["grad_norm"]
        found = {n: v for n, v, b in zip(names, values.tolist(), bad.tolist()) if b}
        what = ", ".join(f"{n} = {v}" for n, v in found.items()) or "a value on another rank"
        if self.skipped >= self.allowed:
            raise NonFiniteError(f"{self.where}: step {step + 1}: non-finite {what}; batch samples {list(tokens)} "
                                 f"(skip_nonfinite = {self.allowed} steps allowed, {self.skipped} skipped)")
        self.skipped += 1
        log.warning("%s: step %d: non-finite %s; batch samples %s; step skipped (%d of %d allowed)", self.where,
                    step + 1, what, list(tokens), self.skipped, self.allowed)
        return False


def check_finite_weights(state: dict, where: str) -> None:
    """Raise NonFiniteError naming the first tensor of the state dict `state` that holds a NaN or infinity:
    such weights are never checkpointed or published."""
    for name, value in state.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise NonFiniteError(f"{where}: weight {name} holds non-finite values; not saved")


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


# -- metrics file, checkpoints ---------------------------------------------------------------------------------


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


def resume(env: WorkerEnv, model: nn.Module, optimizer, run_log: RunLog | None) -> tuple[int, dict]:
    """(step, last metrics) of the checkpoint Ray Train handed this attempt, restored into the model, the
    optimiser and rank 0's run log; (0, {}) on a fresh start."""
    if not env.checkpoint:
        return 0, {}
    state = load_checkpoint(env.checkpoint, model, optimizer)
    if run_log:
        run_log.restore(env.checkpoint)
    return state["step"], state["metrics"]


def checkpoint(env: WorkerEnv, run_log: RunLog | None, model: nn.Module, optimizer, schedule, step: int,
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


# -- Ray Train -------------------------------------------------------------------------------------------------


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
