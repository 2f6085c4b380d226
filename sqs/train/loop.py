"""The one training loop: pre-training and every fine-tuning head run it, under one Ray Train launcher.

    fit(head, cfg, data, export, out, scaling_config=..., storage_path=...)   # TorchTrainer; writes `out`
    train(head, cfg, data_root, export_root, log_dir, env)                     # the loop itself (one rank)
    model, config = read_output(head, folder)                                  # what fit wrote, for inference

A head (pre-training's reconstruction, occupancy, detection, ...) is a small object that says what is
particular to its task (`Head` below): its model, the samples it reads, its loss terms, its per-batch metrics
and previews; the configuration is a Recipe (sqs/train/recipe.py) with the head's own fields. Everything else
is this loop's, the same for every head:

- the training split's labelled share (sqs.train.labels), written to labelled_samples.json;
- the same initial weights on every rank (torch seeded with cfg.seed before the head builds the model);
- AdamW with the backbone's multiplier and the head's name multipliers, warm-up + cosine (sqs.train.optim);
- the step batches of a (seed, epoch) permutation (sqs/train/step_batches.py), torch reseeded every step from
  (seed, rank, step) (dropout, denoising noise), so a resumed run repeats the uninterrupted one;
- each step: forward and loss terms (sqs/train/mixed_precision.py: autocast, loss scaling), backward, clip, the
  non-finite check of every term and the gradient norm (sqs/train/nonfinite.py), the optimiser step;
- rank 0's metrics.jsonl (and TensorBoard events) and previews/ (sqs/train/run_log.py), checkpoints with resume
  (sqs/train/checkpoint.py); the `fail_at_step` test hook;
- where it runs: one process, or a Ray Train worker (sqs/train/worker_env.py) under the launcher
  (sqs/train/launch.py); on CUDA, pinned batches copied with non_blocking (`batch_loader`, the heads'
  to_device) and cudnn.benchmark (worker_env.use_device).

`fit` (for the fine-tuning heads; pre-training's own fit writes its config.json) writes model.pt (the state dict,
checked finite), config.json ({"finetune": the resolved configuration, "model": the model's configuration,
"world_size", "use_gpu"}), metrics.jsonl and labelled_samples.json.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from sqs.data.dataset import ShardDataset
from sqs.model.exported_queries import read_config
from sqs.progress import Meter
from sqs.train.checkpoint import resume, save_and_report, step_seed
from sqs.train.labels import write_label_subset
from sqs.train.launch import launch
from sqs.train.mixed_precision import MixedPrecision
from sqs.train.nonfinite import NonFiniteGuard
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr
from sqs.train.recipe import Recipe
from sqs.train.run_log import RunLog, StepLog, mean_over_ranks
from sqs.train.step_batches import EpochIndexed, StepBatches
from sqs.train.worker_env import WorkerEnv, ray_worker_env, use_device

log = logging.getLogger("sqs.train.loop")

CONFIG = "config.json"
MODEL = "model.pt"


class Head:
    """What one task adds to the loop; a head subclasses this and overrides what its task needs.
    `name` names its stage (logs, errors, the Ray Train run).

    To override:
    build(cfg, export_dir) -> (model, loaded): the model with the weights the configuration asks for (a
        pre-trained backbone, backbone_weights); `loaded` says what was loaded (summary fields `loaded_*`).
    samples(cfg, dataset, positions, export_dir, model) -> a dataset of `dataset`'s `positions` with
        `set_epoch(e)`, `__getitem__(i)` and `collate(items)`; a batch is a dict with "tokens" (sample tokens).
    losses(cfg, model) -> step(model, batch) -> (terms, output): terms maps names to scalar tensors ("loss", the
        one to minimise) or None (undefined for this batch); every defined term is checked finite.
    For `fit` and `read_output` (what inference reads):
    model_config(cfg, export_meta) -> the model's configuration (a dataclass, written into config.json), given
        the export's config.json (or None without an export input); model_from_config(config) -> the model.
    With defaults:
    dataset_options(cfg) -> extra ShardDataset arguments (the detector's past frames); {}.
    name_mults(cfg) -> {parameter name part: LR factor} for sqs.train.optim.build_optimizer; {}.
    to_device(batch, device) -> the batch's tensors (and exported queries) on `device`.
    batch_metrics(output, batch) -> {name: float or None}, logged beside the terms; {}.
    preview(cfg, step, total, output) -> an (H, W, 3) uint8 picture for previews/, or None (the default).
    find_unused_parameters(cfg) -> whether DDP must expect parameters without gradients; False.
    """

    name = "train"

    def build(self, cfg: Recipe, export_dir: str | Path | None) -> tuple[nn.Module, dict]:
        raise NotImplementedError

    def samples(self, cfg: Recipe, dataset: ShardDataset, positions: list[int], export_dir, model: nn.Module):
        raise NotImplementedError

    def losses(self, cfg: Recipe, model: nn.Module) -> Callable[[nn.Module, dict], tuple[dict, Any]]:
        raise NotImplementedError

    def model_config(self, cfg: Recipe, export_meta: dict | None) -> Any:
        raise NotImplementedError

    def model_from_config(self, config: dict) -> nn.Module:
        raise NotImplementedError

    def dataset_options(self, cfg: Recipe) -> dict:
        return {}

    def name_mults(self, cfg: Recipe) -> dict[str, float]:
        return {}

    def to_device(self, batch: dict, device) -> dict:
        out = {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}
        if "pretrained" in batch:  # sqs.model.interaction.PretrainedQueries
            out["pretrained"] = batch["pretrained"].to(device, non_blocking=True)
        return out

    def batch_metrics(self, output: Any, batch: dict) -> dict:
        return {}

    def preview(self, cfg: Recipe, step: int, total: int, output: Any) -> np.ndarray | None:
        return None

    def find_unused_parameters(self, cfg: Recipe) -> bool:
        return False


class InjectedFailure(RuntimeError):
    """Raised by the `fail_at_step` test hook."""


def read_export_config(export_dir: str | Path | None) -> dict | None:
    """The export's config.json (sqs/model/exported_queries.py `read_config`), or None without an export folder."""
    return read_config(export_dir) if export_dir else None


def make_optimizer(head: Head, cfg: Recipe, model: torch.nn.Module) -> torch.optim.Optimizer:
    """The run's AdamW (sqs/train/optim.py): the backbone at cfg.backbone_lr_mult, the head's name_mults."""
    return build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult, name_mults=head.name_mults(cfg))


def batch_loader(samples, sampler: StepBatches, workers: int, device: torch.device) -> DataLoader:
    """The DataLoader of one rank's step batches. Pinned on CUDA, so that to_device's non_blocking copies are
    asynchronous (from pageable memory they are synchronous); on CPU pinning would cost a copy for nothing."""
    return DataLoader(EpochIndexed(samples), batch_sampler=sampler, collate_fn=samples.collate, num_workers=workers,
                      persistent_workers=workers > 0, pin_memory=torch.device(device).type == "cuda")


def train(head: Head, cfg: Recipe, data_root: str | Path, export_root: str | Path | None = None,
          log_dir: str | Path | None = None, env: WorkerEnv | None = None,
          progress: Callable[..., None] | None = None) -> dict | None:  # fmt: skip
    """Run (or resume) training on one rank. Returns rank 0's summary (the last logged metrics, steps,
    resumed_from, world_size, labelled, what was loaded, median samples/s); None on the other ranks. Rank 0
    tells `progress` (sqs/progress.py) each step: step / total, the last logged loss, the rate and the ETA."""
    env = env or WorkerEnv()
    rank, world, device = env.rank, env.world_size, use_device(env.device)
    if cfg.batch_size % world:
        raise ValueError(f"{head.name}.batch_size ({cfg.batch_size}) must be a multiple of the {world} workers")
    dataset = ShardDataset(data_root, split=cfg.split or None, flip_prob=cfg.flip_prob, seed=cfg.seed,
                           **head.dataset_options(cfg))  # fmt: skip
    positions = cfg.sample_positions(len(dataset))  # the label subset, or pre-training's data subset
    total = cfg.total_steps(len(positions))

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    model, loaded = head.build(cfg, export_root)
    samples = head.samples(cfg, dataset, positions, export_root, model)
    model.to(device)
    optimizer = make_optimizer(head, cfg, model)
    schedule = Schedule(cfg.lr, cfg.warmup_steps, total, cfg.warmup_init_lr, cfg.min_lr_ratio,
                        cfg.steps_per_epoch(len(positions)))
    step_fn = head.losses(cfg, model)
    run_log = RunLog(log_dir) if rank == 0 and log_dir is not None else None
    if run_log:
        write_label_subset(log_dir, dataset, positions, cfg.label_fraction, cfg.label_seed)
    step, last = resume(env, model, optimizer, run_log)
    resumed_from = step
    guard = NonFiniteGuard(head.name, cfg.skip_nonfinite, world, device)
    amp = MixedPrecision(cfg.precision, device, loss_scale=cfg.loss_scale, scope=cfg.autocast_scope, world_size=world)
    guard.skipped = int(last.get("nonfinite_steps", 0) or 0)
    model = env.wrap(amp.prepare(model))
    model.train()
    sampler = StepBatches(len(samples), rank, world, cfg.batch_size // world, cfg.seed, step)
    batches = iter(batch_loader(samples, sampler, cfg.loader_workers, device))
    step_log = StepLog(cfg.batch_size, len(samples), resumed_from)
    meter = Meter(total, progress if rank == 0 else None, unit="step", per_unit=cfg.batch_size)
    while step < total:
        t0 = time.perf_counter()
        batch = head.to_device(next(batches), device)
        torch.manual_seed(step_seed(cfg.seed, rank, step))  # dropout, denoising noise: a function of the step
        lr = schedule(step)
        set_lr(optimizer, lr)
        with amp.autocast():
            terms, output = step_fn(model, batch)
        optimizer.zero_grad(set_to_none=True)
        amp.backward(terms["loss"])
        if cfg.fail_at_step == step + 1 and env.checkpoint is None and rank == world - 1:
            # After backward: DDP's all-reduce has waited for every rank, so each has handed Ray Train its
            # last report and the checkpoint is registered before the failure is seen.
            raise InjectedFailure(f"{head.name}: fail_at_step={cfg.fail_at_step} on rank {rank} (test hook)")
        amp.unscale(optimizer)
        grad_norm = clip_gradients(model.parameters(), cfg.clip_grad_norm)
        if amp.overflowed(step, terms, grad_norm) or guard.check(step, terms, grad_norm, batch["tokens"]):
            amp.step(optimizer)
        amp.update()
        step += 1

        checkpointing = step % cfg.checkpoint_every == 0 or step == total
        if step % cfg.log_every == 0 or checkpointing:
            values = {k: None if v is None else v.item() for k, v in terms.items()}
            values["grad_norm"] = float(grad_norm)
            if amp.loss_scale is not None:
                values["loss_scale"] = amp.loss_scale
            values.update(head.batch_metrics(output, batch))
            seconds = time.perf_counter() - t0
            values = mean_over_ranks(values, world, device)
            last = dict(step_log.record(step, lr, values, seconds), nonfinite_steps=guard.skipped)
            if run_log:
                run_log.write(last)
                log.info("%s step %d/%d loss %s, %s samples/s", head.name, step, total, last["loss"],
                         last["samples_per_s"])  # fmt: skip
        picture = head.preview(cfg, step, total, output) if run_log else None
        if picture is not None:
            run_log.preview(step, picture)
        if checkpointing:
            save_and_report(env, run_log, model, optimizer, schedule, step, cfg.seed, last)
        meter.update(step, loss=last.get("loss"))
    if rank != 0:
        return None
    return dict(last, steps=total, resumed_from=resumed_from, world_size=world, labelled=len(positions),
                **{f"loaded_{k}": v for k, v in loaded.items()}, **step_log.median())


# -- Ray Train -------------------------------------------------------------------------------------------------


def local(value):
    """A folder given as a path, or as a zero-argument callable that fetches it onto this machine."""
    return value() if callable(value) else value


def train_worker(config: dict) -> dict | None:
    """Ray Train's function on every worker. config: {"head": the Head, "cfg": its configuration, "data" /
    "export": the dataset / export folder, or zero-argument callables returning them on the worker's machine
    (export may be None), "log_dir": rank 0's live folder or None, "threads": torch threads per worker or None,
    "progress": the stage's progress report or None}."""
    head, cfg = config["head"], config["cfg"]
    with ray_worker_env(config, find_unused_parameters=head.find_unused_parameters(cfg)) as env:
        return train(head, cfg, local(config["data"]), local(config.get("export")), config.get("log_dir"), env,
                     config.get("progress"))


def fit(head: Head, cfg: Recipe, data: str | Path | Callable[[], str], export: str | Path | Callable[[], str] | None,
        out: str | Path, *, scaling_config, storage_path: str, storage_filesystem=None, failure_config=None,
        threads: int | None = None, progress: Callable[..., None] | None = None) -> dict:  # fmt: skip
    """Run `train_worker` under a TorchTrainer and write into the local folder `out`: model.pt, config.json,
    metrics.jsonl, labelled_samples.json (module docstring). Calling it again with the same storage_path
    resumes from the last checkpoint. `progress` travels into rank 0 (it must pickle). Returns rank 0's
    summary."""
    state, summary = launch(train_worker, {"head": head, "cfg": cfg, "data": data, "export": export,
                                           "progress": progress}, out,
                            scaling_config=scaling_config, storage_path=storage_path,
                            storage_filesystem=storage_filesystem, failure_config=failure_config, name=head.name,
                            threads=threads)  # fmt: skip
    write_output(head, out, state["model"], cfg, local(export), world_size=scaling_config.num_workers,
                 use_gpu=scaling_config.use_gpu)  # fmt: skip
    return summary


def write_output(head: Head, out: str | Path, model_state: dict[str, Tensor], cfg: Recipe,
                 export_root: str | Path | None, **extra) -> None:  # fmt: skip
    """model.pt (the state dict) and config.json ({"finetune": cfg, "model": the model's configuration,
    **extra}): what `read_output` reads."""
    out = Path(out)
    torch.save(model_state, out / MODEL)
    model_cfg = head.model_config(cfg, read_export_config(export_root))
    config = {"finetune": dataclasses.asdict(cfg), "model": dataclasses.asdict(model_cfg), **extra}
    (out / CONFIG).write_text(json.dumps(config, indent=2))


def read_output(head: Head, folder: str | Path, map_location="cpu") -> tuple[nn.Module, dict]:
    """A fine-tuning output folder -> (the model with its weights, in eval mode; its config.json)."""
    folder = Path(folder)
    for name in (MODEL, CONFIG):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder}: no {name}; expected a {head.name} output folder")
    config = json.loads((folder / CONFIG).read_text())
    model = head.model_from_config(config["model"])
    model.load_state_dict(torch.load(folder / MODEL, map_location=map_location, weights_only=True))
    return model.eval(), config
