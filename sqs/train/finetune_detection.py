"""Detection fine-tuning (SparseBEV-style, sqs/model/detector.py): the per-worker loop for Ray Train and its launcher.

    fit(cfg, data, out, scaling_config=..., storage_path=..., export=...)   # TorchTrainer; writes `out`
    train(cfg, data_root, log_dir, env, export_root)                       # the loop itself (one rank)

Variants (the paper's Table 2 rows, and the ablation's):
    scratch   the detector alone (its backbone from `backbone_weights`, e.g. SparseBEV's nuImages R50, or random);
    backbone  + the pre-trained backbone (and FPN, where its width matches) from the export's `backbone.pt`;
    queries   + the query interaction with the exported Gaussian queries, backbone as in scratch;
    sqs       both (the paper's "SparseBEV + SQS").
Label fractions: `label_fraction` keeps that share of the training samples, chosen by `label_seed` exactly as the
occupancy fine-tuning chooses them (sqs.train.labels: nested across fractions); the chosen tokens are written to
labelled_samples.json.

The loop is pre-training's (sqs/train/pretrain.py, with the batching, logging and checkpoints of sqs/train/run.py):
every rank builds the same model, DDP wraps it, each rank reads a strided slice of a (seed, epoch) permutation;
a step is forward (with query denoising), Hungarian-matched focal + L1 loss on every decoder step
(sqs/train/detection_loss.py), backward, clip at 35, AdamW. SparseBEV's schedule and multipliers: peak 2e-4,
backbone x 0.1, the sampling offsets x 0.1, weight decay 0.01, 500 warm-up steps from 1/3 of the peak, cosine to
1e-3 of the peak. Torch is reseeded from (seed, rank, step) every step, so a resumed run repeats the
uninterrupted one. Rank 0 writes `metrics.jsonl`; `fit` writes `model.pt` (state dict) and `config.json`.

Ground truth for training follows SparseBEV's filters (`make_targets`: detection classes, >= 1 LiDAR point, centre
inside the BEV range). A flipped sample (the dataset's consistent mirror) reads the export's flipped view, what the
frozen model infers from the mirrored images (sqs/train/export.py; an export without it mirrors the plain view's
geometry and keeps its features).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from sqs.data.dataset import ShardDataset
from sqs.model import detector as detectors
from sqs.model.detector import DetectorConfig, SparseBEVDetector
from sqs.train.checkpoint import step_seed
from sqs.train.detection_loss import DetectionLoss, make_targets
from sqs.train.export import BACKBONE, ExportedQueries, read_config
from sqs.train.labels import label_subset, write_label_subset
from sqs.train.optim import Schedule, clip_gradients, set_lr
from sqs.train.run import (EpochIndexed, RunLog, StepBatches, StepLog, WorkerEnv, as_tuples, checkpoint,
                           fill_from_preset, launch, load_backbone, local, mean_over_ranks, ray_worker_env,
                           replace_fields, resume)  # fmt: skip

log = logging.getLogger("sqs.train.finetune_detection")

VARIANTS = {"scratch": (False, False), "backbone": (True, False), "queries": (False, True), "sqs": (True, True)}

_COMMON = dict(model={}, backbone_weights="", split="train", label_fraction=1.0, label_seed=0, weight_decay=0.01,
               clip_grad_norm=35.0, offset_lr_mult=0.1, seed=0)
PRESETS: dict[str, dict] = {
    # SparseBEV R50 704 x 256 (configs/r50_nuimg_704x256.py): 24 epochs at a global batch of 8.
    "paper": dict(_COMMON, steps=0, epochs=24.0, batch_size=8, lr=2e-4, warmup_steps=500, warmup_ratio=1 / 3,
                  min_lr_ratio=1e-3, backbone_lr_mult=0.1, checkpoint_every=2000, log_every=10, flip_prob=0.5,
                  loader_workers=2),
    # Minutes on 2 CPU cores on 256 x 704 shards; the random-init backbone trains at the full LR.
    "demo": dict(_COMMON, steps=300, epochs=0.0, batch_size=2, lr=1e-3, warmup_steps=30, warmup_ratio=1 / 3,
                 min_lr_ratio=1e-2, backbone_lr_mult=1.0, checkpoint_every=100, log_every=1, flip_prob=0.5,
                 loader_workers=0),
    # Seconds: the tiny detector on 64 x 176 shards (tests, the smoke pipeline).
    "tiny": dict(_COMMON, steps=4, epochs=0.0, batch_size=1, lr=2e-3, warmup_steps=0, warmup_ratio=1.0,
                 min_lr_ratio=0.1, backbone_lr_mult=1.0, checkpoint_every=4, log_every=1, flip_prob=0.0,
                 loader_workers=0),
}


@dataclass
class DetectionFinetuneConfig:
    """Everything that determines a detection fine-tuning run (the worker count comes from the `train` table).

    A field left None takes the value of `preset` ("paper", "demo" or "tiny"); `model` holds DetectorConfig
    fields over the detector preset of the same name and, once resolved, every field of it.

    variant: "scratch", "backbone", "queries" or "sqs" (see the module docstring); "" = the pipeline branch's
        variant label (scratch without one).
    backbone_weights: torchvision / mmdetection ResNet checkpoint for the backbone before any export weights.
    split: samples.parquet split trained on ("" = all). label_fraction: share of it kept (0 < f <= 1);
    label_seed: which share.
    steps (0 = epochs x samples / batch_size), epochs, batch_size (global; divides by the workers).
    lr, warmup_steps, warmup_ratio (warm-up starts at ratio x lr), min_lr_ratio: the schedule.
    weight_decay, clip_grad_norm (0 = off), backbone_lr_mult, offset_lr_mult (the sampling offsets' LR factor).
    checkpoint_every, log_every: steps. seed: init, data order, flips, dropout, denoising noise.
    flip_prob: the dataset's consistent flip. loader_workers: DataLoader processes per worker.
    """

    preset: str = "tiny"
    variant: str = ""
    model: dict = field(default_factory=dict)
    backbone_weights: str | None = None
    split: str | None = None
    label_fraction: float | None = None
    label_seed: int | None = None
    steps: int | None = None
    epochs: float | None = None
    batch_size: int | None = None
    lr: float | None = None
    warmup_steps: int | None = None
    warmup_ratio: float | None = None
    min_lr_ratio: float | None = None
    weight_decay: float | None = None
    clip_grad_norm: float | None = None
    backbone_lr_mult: float | None = None
    offset_lr_mult: float | None = None
    checkpoint_every: int | None = None
    log_every: int | None = None
    seed: int | None = None
    flip_prob: float | None = None
    loader_workers: int | None = None

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"finetune_detection.preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.variant and self.variant not in VARIANTS:
            raise ValueError(f"finetune_detection.variant: expected one of {sorted(VARIANTS)} (or '' for the "
                             f"branch's label), got {self.variant!r}")  # fmt: skip
        base = PRESETS[self.preset]
        fill_from_preset(self, base, keep=("preset", "variant", "model"))
        self.model = dataclasses.asdict(replace_fields(detectors.PRESETS[self.preset], {**base["model"], **self.model},
                                                       "finetune_detection.model"))  # fmt: skip
        if not 0 < self.label_fraction <= 1:
            raise ValueError(f"finetune_detection.label_fraction: expected 0 < f <= 1, got {self.label_fraction}")
        if self.steps <= 0 and self.epochs <= 0:
            raise ValueError("finetune_detection: set steps or epochs (both are 0)")
        for name in ("batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"finetune_detection.{name}: expected at least 1, got {getattr(self, name)}")

    @property
    def loads_backbone(self) -> bool:
        return VARIANTS[self.variant or "scratch"][0]

    @property
    def interacts(self) -> bool:
        return VARIANTS[self.variant or "scratch"][1]

    def model_config(self, export_meta: dict | None = None) -> DetectorConfig:
        """The detector's configuration; with the interaction, its Gaussian widths and range from the export."""
        cfg = DetectorConfig(**as_tuples(self.model))
        if not self.interacts:
            return dataclasses.replace(cfg, interaction=False)
        if export_meta is None:
            raise ValueError(f"finetune_detection variant {self.variant!r} needs the export stage's output")
        return dataclasses.replace(cfg, interaction=True, gaussian_dims=int(export_meta["feature_dims"]),
                                   gaussian_param_dims=int(export_meta["param_dims"]),
                                   gaussian_pc_range=tuple(export_meta["pc_range"]))  # fmt: skip

    def total_steps(self, num_samples: int) -> int:
        return self.steps if self.steps > 0 else math.ceil(self.epochs * num_samples / self.batch_size)


# -- data ------------------------------------------------------------------------------------------------------


class DetectionSamples(Dataset):
    """Items of a ShardDataset subset with their training targets and, for the interaction, exported queries.

    Each item: the ShardDataset item plus "targets" (`make_targets`) and, when `queries` (an ExportedQueries) is
    given, "pretrained": that sample's kept Gaussians, in the flipped view when the sample is flipped.
    """

    def __init__(self, dataset: ShardDataset, indices: list[int], pc_range, queries: ExportedQueries | None = None):
        self.dataset, self.indices, self.pc_range, self.queries = dataset, list(indices), tuple(pc_range), queries

    def __len__(self) -> int:
        return len(self.indices)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __getitem__(self, position: int) -> dict:
        index = self.indices[position]
        item, row = self.dataset[index], self.dataset.rows[index]
        points = torch.as_tensor(row["box_num_lidar_pts"], dtype=torch.long)
        item["targets"] = make_targets(item["boxes"], self.pc_range, points)
        if self.queries is not None:
            item["pretrained"] = self.queries.sample(row["shard"], row["row"], bool(item["flipped"]), item["token"])
        return item

    def collate(self, items: list[dict]) -> dict:
        """Stack images (B,N,H,W,3) uint8, intrinsics (B,N,3,3), cam2lidar (B,N,4,4); keep lists of targets,
        tokens, lidar2ego, ego2global; pad the exported queries into one PretrainedQueries."""
        batch = {"images": torch.stack([it["images"] for it in items])}
        for k in ("intrinsics", "cam2lidar"):
            batch[k] = torch.stack([it[k] for it in items]).float()
        for k in ("targets", "lidar2ego", "ego2global"):
            batch[k] = [it[k] for it in items]
        batch["tokens"] = [it["token"] for it in items]
        if self.queries is not None:
            batch["pretrained"] = self.queries.batch([it["pretrained"] for it in items])
        return batch


def to_device(batch: dict, device) -> dict:
    out = dict(batch)
    for k in ("images", "intrinsics", "cam2lidar"):
        out[k] = batch[k].to(device, non_blocking=True)
    out["targets"] = [{k: v.to(device) for k, v in t.items()} for t in batch["targets"]]
    if "pretrained" in batch:
        out["pretrained"] = batch["pretrained"].to(device)
    return out


# -- model -----------------------------------------------------------------------------------------------------


def build_model(cfg: DetectionFinetuneConfig, export_dir: str | Path | None = None) -> tuple[SparseBEVDetector, dict]:
    """The detector of `cfg`: `backbone_weights` first, then for the backbone variants the export's backbone (and
    its FPN where the shapes fit). Returns (model, what was loaded)."""
    needs_export = cfg.interacts or cfg.loads_backbone
    if needs_export and export_dir is None:
        raise ValueError(f"finetune_detection variant {cfg.variant!r} needs the export stage's output")
    meta = read_config(export_dir) if needs_export else None
    model = SparseBEVDetector(cfg.model_config(meta))
    loaded = {"backbone_weights": cfg.backbone_weights or None, "export_backbone": False, "export_fpn": False}
    if cfg.backbone_weights:
        load_backbone(model.backbone, cfg.backbone_weights, "finetune_detection.backbone_weights")
    if cfg.loads_backbone:
        loaded.update(load_export_encoder(export_dir, model))
    return model, loaded


def load_export_encoder(export_dir: str | Path, model: SparseBEVDetector) -> dict:
    """The pre-trained backbone from the export's backbone.pt (strictly: the ResNet depths must agree), and its
    FPN when it has the detector's width (SparseBEV's D = 256 against a pre-training D of 128 leaves the FPN
    freshly initialised). Returns {"export_backbone": True, "export_fpn": bool}."""
    path = Path(export_dir) / BACKBONE
    state = torch.load(path, map_location="cpu", weights_only=True)
    backbone = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("backbone.")}
    try:
        model.backbone.load_state_dict(backbone, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{path}: the pre-trained backbone does not fit the detector's ResNet-{model.cfg.depth} "
                         f"(pre-train and fine-tune with the same depth): {e}") from e  # fmt: skip
    fpn = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("fpn.")}
    own = model.fpn.state_dict()
    fits = set(fpn) == set(own) and all(fpn[k].shape == own[k].shape for k in own)
    if fits:
        model.fpn.load_state_dict(fpn, strict=True)
    return {"export_backbone": True, "export_fpn": fits}


def build_optimizer(model: nn.Module, cfg: DetectionFinetuneConfig) -> torch.optim.AdamW:
    """AdamW in three groups with their LR factors (SparseBEV's paramwise_cfg): the backbone (backbone_lr_mult),
    the adaptive sampling offsets (offset_lr_mult), the rest (1). Frozen parameters are left out."""
    groups = {"backbone": [], "sampling_offset": [], "rest": []}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if name.startswith("backbone."):
            groups["backbone"].append(p)
        else:
            groups["sampling_offset" if ".sampling_offset." in name else "rest"].append(p)
    mults = {"backbone": cfg.backbone_lr_mult, "sampling_offset": cfg.offset_lr_mult, "rest": 1.0}
    param_groups = [{"params": ps, "name": k, "lr_mult": mults[k], "lr": cfg.lr * mults[k]}
                    for k, ps in groups.items() if ps]  # fmt: skip
    return torch.optim.AdamW(param_groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


# -- the loop --------------------------------------------------------------------------------------------------


def train(cfg: DetectionFinetuneConfig, data_root: str | Path, log_dir: str | Path | None = None,
          env: WorkerEnv | None = None, export_root: str | Path | None = None) -> dict | None:  # fmt: skip
    """Run (or resume) detection fine-tuning on one rank. Returns rank 0's summary; None on the other ranks."""
    env = env or WorkerEnv()
    rank, world, device = env.rank, env.world_size, env.device
    if cfg.batch_size % world:
        raise ValueError(f"finetune_detection.batch_size ({cfg.batch_size}) must be a multiple of the {world} workers")
    dataset = ShardDataset(data_root, split=cfg.split or None, flip_prob=cfg.flip_prob, seed=cfg.seed)
    indices = label_subset(len(dataset), cfg.label_fraction, cfg.label_seed)
    total = cfg.total_steps(len(indices))

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    model, loaded = build_model(cfg, export_root)
    queries = ExportedQueries(export_root) if cfg.interacts else None
    samples = DetectionSamples(dataset, indices, model.cfg.pc_range, queries)
    model.to(device)
    optimizer = build_optimizer(model, cfg)
    schedule = Schedule(cfg.lr, cfg.warmup_steps, total, cfg.warmup_ratio * cfg.lr, cfg.min_lr_ratio)
    criterion = DetectionLoss(model.cfg.num_classes).to(device)
    run_log = RunLog(log_dir) if rank == 0 and log_dir is not None else None
    if run_log:
        write_label_subset(log_dir, dataset, indices, cfg.label_fraction, cfg.label_seed)
    step, last = resume(env, model, optimizer, run_log)
    resumed_from = step
    model = env.wrap(model)
    model.train()
    sampler = StepBatches(len(samples), rank, world, cfg.batch_size // world, cfg.seed, step)
    batches = iter(DataLoader(EpochIndexed(samples), batch_sampler=sampler, collate_fn=samples.collate,
                              num_workers=cfg.loader_workers, persistent_workers=cfg.loader_workers > 0))  # fmt: skip
    step_log = StepLog(cfg.batch_size, len(samples), resumed_from)
    while step < total:
        t0 = time.perf_counter()
        batch = to_device(next(batches), device)
        torch.manual_seed(step_seed(cfg.seed, rank, step))  # dropout and denoising noise
        lr = schedule(step)
        set_lr(optimizer, lr)
        out = model(batch["images"], batch["intrinsics"], batch["cam2lidar"], batch["targets"],
                    batch.get("pretrained"))  # fmt: skip
        losses = criterion(out, batch["targets"])
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        grad_norm = clip_gradients(model.parameters(), cfg.clip_grad_norm)
        optimizer.step()
        step += 1

        checkpointing = step % cfg.checkpoint_every == 0 or step == total
        if step % cfg.log_every == 0 or checkpointing:
            values = {k: float(v) for k, v in losses.items()}
            values["grad_norm"] = float(grad_norm)
            seconds = time.perf_counter() - t0
            values = mean_over_ranks(values, world, device)
            last = step_log.record(step, lr, values, seconds)
            if run_log:
                run_log.write(last)
                log.info("finetune_detection[%s] step %d/%d loss %s", cfg.variant, step, total, last["loss"])
        if checkpointing:
            checkpoint(env, run_log, model, optimizer, schedule, step, cfg.seed, last)
    if rank != 0:
        return None
    return dict(last, steps=total, resumed_from=resumed_from, world_size=world, train_samples=len(samples),
                **{f"loaded_{k}": v for k, v in loaded.items()}, **step_log.median())


# -- Ray Train -------------------------------------------------------------------------------------------------


def train_worker(config: dict) -> dict | None:
    """Ray Train's function on every worker. config: {"finetune": DetectionFinetuneConfig fields, "data" and
    "export": folders or zero-argument callables returning them on the worker's machine ("export" may be None),
    "log_dir", "threads"}."""
    cfg = DetectionFinetuneConfig(**config["finetune"])
    with ray_worker_env(config) as env:
        return train(cfg, local(config["data"]), config.get("log_dir"), env, local(config.get("export")))


def fit(cfg: DetectionFinetuneConfig, data: str | Path | Callable[[], str], out: str | Path, *, scaling_config,
        storage_path: str, storage_filesystem=None, failure_config=None, export=None, name: str = "finetune_detection",
        threads: int | None = None) -> dict:  # fmt: skip
    """Run `train_worker` under a TorchTrainer and write into the local folder `out`: model.pt (state dict),
    config.json (the resolved configuration and the detector's), metrics.jsonl, labelled_samples.json. Calling
    it again with the same storage_path and name resumes from the last checkpoint. Returns rank 0's summary."""
    state, summary = launch(train_worker, {"finetune": dataclasses.asdict(cfg), "data": data, "export": export},
                            out, scaling_config=scaling_config, storage_path=storage_path,
                            storage_filesystem=storage_filesystem, failure_config=failure_config, name=name,
                            threads=threads)  # fmt: skip
    out = Path(out)
    torch.save(state["model"], out / "model.pt")
    meta = read_config(local(export)) if cfg.interacts else None
    (out / "config.json").write_text(json.dumps({
        "finetune": dataclasses.asdict(cfg), "detector": dataclasses.asdict(cfg.model_config(meta)),
        "world_size": scaling_config.num_workers, "use_gpu": scaling_config.use_gpu,
    }, indent=2))  # fmt: skip
    return summary


def load_trained(folder: str | Path, map_location="cpu") -> tuple[SparseBEVDetector, dict]:
    """A fitted detector from `fit`'s output folder (model.pt + config.json), in eval mode; and its config.json."""
    folder = Path(folder)
    config = json.loads((folder / "config.json").read_text())
    model = SparseBEVDetector(DetectorConfig(**as_tuples(config["detector"])))
    model.load_state_dict(torch.load(folder / "model.pt", map_location=map_location, weights_only=True))
    return model.eval(), config


# -- inference -------------------------------------------------------------------------------------------------


@torch.no_grad()
def predict(model: SparseBEVDetector, data_root: str | Path, split: str | None = None,
            export_dir: str | Path | None = None, batch_size: int = 1, device="cpu",
            max_samples: int = 0) -> dict[str, list[dict]]:  # fmt: skip
    """Detections of every sample of `split` (None: all; `max_samples` > 0: its first n) as nuScenes result boxes,
    global frame, keyed by sample token in dataset order (sqs/eval/nuscenes_json.py); with the interaction, the
    exported queries of `export_dir` (plain view). Unflipped, in eval mode."""
    from sqs.eval.nuscenes_json import sample_results

    dataset = ShardDataset(data_root, split=split)
    queries = ExportedQueries(export_dir) if model.cfg.interaction else None
    if model.cfg.interaction and export_dir is None:
        raise ValueError("predict: the detector uses the query interaction; pass the export folder")
    count = min(len(dataset), max_samples) if max_samples > 0 else len(dataset)
    samples = DetectionSamples(dataset, list(range(count)), model.cfg.pc_range, queries)
    loader = DataLoader(samples, batch_size=batch_size, shuffle=False, collate_fn=samples.collate)
    model.to(device).eval()
    results = {}
    for batch in loader:
        batch = to_device(batch, device)
        out = model(batch["images"], batch["intrinsics"], batch["cam2lidar"], pretrained=batch.get("pretrained"))
        for token, det, l2e, e2g in zip(batch["tokens"], model.predict(out), batch["lidar2ego"], batch["ego2global"]):
            d = {k: v.cpu().numpy() for k, v in det.items()}
            results[token] = sample_results(token, d["centers"], d["sizes"], d["yaws"], d["velocities"], d["scores"],
                                            d["labels"], np.asarray(l2e), np.asarray(e2g))  # fmt: skip
    return results
