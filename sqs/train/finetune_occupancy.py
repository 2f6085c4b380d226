"""Occupancy fine-tuning (the paper's Tables 1 and 3, Fig. 4) and its evaluation.

    fit(cfg, data, export, out, scaling_config=..., storage_path=...)   # TorchTrainer over `train_worker`
    train(cfg, data_root, export_root, log_dir, env)                     # the loop itself (one rank), also without Ray
    evaluate(finetune_dir, data_root, export_root, split, device)        # IoU / mIoU of a fine-tuned model

Modes (the pipeline's variants, one parallel branch each; the rows of the paper's Table 3):
    scratch   GaussianFormer alone: no SQS pre-training at all;
    backbone  the backbone + FPN start from the pre-trained ones (export's backbone.pt);
    queries   the query interaction reads the exported Gaussian queries; the backbone starts as in scratch;
    sqs       both.
"Starts as in scratch" is `backbone_weights` (a torchvision / mmdetection ResNet checkpoint, e.g. the FCOS3D R101
GaussianFormer starts from) or random init when it is empty, for every mode that does not load the pre-trained one.

Label fractions (Fig. 4): `label_fraction` of the training split's samples, nested across fractions
(sqs.train.labels); the subset is written into the output (labelled_samples.json).

The loop is the pre-training loop's (sqs.train.pretrain and sqs.train.run: the same step batches over
(seed, epoch) permutations, per-step reseeding, warm-up + cosine schedule, AdamW with a backbone multiplier,
gradient clipping, Ray Train checkpoints, metrics.jsonl) with the occupancy model and loss in place of the
reconstruction ones. Defaults follow GaussianFormer's training recipe (reference/model.md §2.11): AdamW 2e-4,
weight decay 0.01, backbone x 0.1, 500 warm-up steps, cosine to 0.1 x, clip 35, 20 epochs, random flip.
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

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from sqs.data.dataset import ShardDataset
from sqs.eval.occupancy import OccupancyMetric
from sqs.model.occupancy import (NUM_SEMANTIC_CLASSES, OCCUPANCY_PRESETS, InteractionConfig, OccupancyConfig,
                                 OccupancyModel)  # fmt: skip
from sqs.model.pretrainer import ModelConfig
from sqs.train.checkpoint import step_seed
from sqs.train.export import BACKBONE, ExportedQueries, read_config
from sqs.train.labels import label_subset, write_label_subset
from sqs.train.occupancy_loss import OccupancyLossConfig, occupancy_loss
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr
from sqs.train.pretrain import network_inputs
from sqs.train.run import (RunLog, StepBatches, StepLog, WorkerEnv, as_tuples, checkpoint, fill_from_preset,
                           launch, load_backbone, local, mean_over_ranks, ray_worker_env, replace_fields,
                           resume)  # fmt: skip

log = logging.getLogger("sqs.train.finetune_occupancy")

MODES = ("scratch", "backbone", "queries", "sqs")
LOADS_BACKBONE = ("backbone", "sqs")
USES_QUERIES = ("queries", "sqs")
# The occupancy Gaussians' layout (OccupancyConfig.gaussian_net), recorded in the resolved `model` fields.
LAYOUT = {"has_color": False, "num_semantics": NUM_SEMANTIC_CLASSES, "sh_degree": None}

PRESETS: dict[str, dict] = {
    # GaussianFormer-25600's recipe on the paper's image encoder; batch 8 over the GPUs (1 per GPU in its config).
    "paper": dict(
        model={}, interaction={}, loss={}, backbone_weights="", input_size=(864, 1600), split="train",
        label_fraction=1.0, label_seed=0, steps=0, epochs=20.0, batch_size=8, lr=2e-4, warmup_steps=500,
        warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01, clip_grad_norm=35.0, backbone_lr_mult=0.1,
        checkpoint_every=2000, log_every=10, seed=0, flip_prob=0.5, loader_workers=2,
    ),
    # Minutes on 2 CPU cores: the demo network with 1,000 Gaussians of 0.08-1.0 m on 128 x 352 inputs, 300 steps
    # of 1 sample at a higher peak LR with a short warm-up. The high LR is what a few hundred steps need: the
    # empty Gaussian starts at weight 10, so every voxel begins as "empty" and the class scores must grow by
    # several units before any voxel flips (at 1e-3, 300 steps barely start; at 5e-3 the train-set IoU passes 45%).
    "demo": dict(
        model={"num_gaussians": 1000, "scale_range": (0.08, 1.0)}, interaction={}, loss={}, backbone_weights="",
        input_size=(128, 352), split="train", label_fraction=1.0, label_seed=0, steps=300, epochs=0.0,
        batch_size=1, lr=5e-3, warmup_steps=30, warmup_init_lr=1e-6, min_lr_ratio=0.1, weight_decay=0.01,
        clip_grad_norm=35.0, backbone_lr_mult=1.0, checkpoint_every=100, log_every=1, seed=0, flip_prob=0.5,
        loader_workers=0,
    ),
}  # fmt: skip


@dataclass
class FinetuneConfig:
    """Everything that determines a fine-tuning run (workers come from the pipeline's `train` table).

    A field left None takes the value of `preset` (PRESETS); after construction every field is concrete.

    preset: "paper" or "demo"; also names the occupancy model preset (sqs.model.occupancy.OCCUPANCY_PRESETS).
    mode: scratch | backbone | queries | sqs; None in a pipeline = the branch's variant label.
    model: ModelConfig fields over the model preset (the Gaussian network: num_gaussians, num_layers, ...);
        depth, embed_dims and fpn_strides must match the pre-training's when the backbone is loaded.
    interaction: InteractionConfig fields (k, num_heads, dropout, layers, knn_chunk); `enabled` and the widths
        follow the mode and the export.
    loss: OccupancyLossConfig fields (ce_weight, lovasz_weight, class_weighted).
    backbone_weights: a ResNet checkpoint for modes that do not load the pre-trained backbone ("" = random).
    input_size: (H, W) the images are resized to before the network.
    split: the training split. label_fraction: the share of it used, in (0, 1]; label_seed: which share.
    steps / epochs, batch_size (global), lr, warmup_steps, warmup_init_lr, min_lr_ratio, weight_decay,
    clip_grad_norm, backbone_lr_mult, checkpoint_every, log_every, seed, flip_prob, loader_workers:
        as in sqs.train.pretrain.PretrainConfig.
    """

    preset: str = "demo"
    mode: str | None = None
    model: dict = field(default_factory=dict)
    interaction: dict = field(default_factory=dict)
    loss: dict = field(default_factory=dict)
    backbone_weights: str | None = None
    input_size: tuple[int, int] | None = None
    split: str | None = None
    label_fraction: float | None = None
    label_seed: int | None = None
    steps: int | None = None
    epochs: float | None = None
    batch_size: int | None = None
    lr: float | None = None
    warmup_steps: int | None = None
    warmup_init_lr: float | None = None
    min_lr_ratio: float | None = None
    weight_decay: float | None = None
    clip_grad_norm: float | None = None
    backbone_lr_mult: float | None = None
    checkpoint_every: int | None = None
    log_every: int | None = None
    seed: int | None = None
    flip_prob: float | None = None
    loader_workers: int | None = None

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"finetune.preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"finetune.mode: expected one of {MODES}, got {self.mode!r}")
        base = PRESETS[self.preset]
        fill_from_preset(self, base, keep=("preset", "mode", "model", "interaction", "loss"))
        occ = OCCUPANCY_PRESETS[self.preset]
        # The layout fields are the occupancy model's own: a value other than that or the preset's default (what
        # configs resolved before the layout was recorded hold) is a setting that would silently not apply.
        wrong = [k for k, v in LAYOUT.items() if self.model.get(k, v) not in (v, getattr(occ.net, k))]
        if wrong:
            raise ValueError(f"finetune.model: {wrong} are fixed by the occupancy layout ({LAYOUT})")
        net = replace_fields(occ.net, {**base["model"], **self.model}, "finetune.model")
        self.model = dataclasses.asdict(dataclasses.replace(net, **LAYOUT))  # what the model really uses
        interaction = replace_fields(occ.interaction, {**base["interaction"], **self.interaction},
                                     "finetune.interaction")  # fmt: skip
        self.interaction = dataclasses.asdict(interaction)
        self.loss = dataclasses.asdict(replace_fields(OccupancyLossConfig(), {**base["loss"], **self.loss},
                                                      "finetune.loss"))  # fmt: skip
        self.input_size = tuple(self.input_size)
        if not 0.0 < self.label_fraction <= 1.0:
            raise ValueError(f"finetune.label_fraction: expected a share in (0, 1], got {self.label_fraction}")
        if self.steps <= 0 and self.epochs <= 0:
            raise ValueError("finetune: set steps or epochs (both are 0)")
        for name in ("batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"finetune.{name}: expected at least 1, got {getattr(self, name)}")

    def occupancy_config(self, export_config: dict | None = None) -> OccupancyConfig:
        """The model's configuration; the interaction is enabled for the query modes, its widths from the
        export's config.json."""
        if self.mode not in MODES:
            raise ValueError(f"finetune.mode: expected one of {MODES} (set it, or run as a pipeline variant), "
                             f"got {self.mode!r}")  # fmt: skip
        qi = dict(self.interaction, enabled=self.mode in USES_QUERIES)
        if qi["enabled"]:
            if export_config is None:
                raise ValueError(f"finetune mode {self.mode!r} reads exported queries: it needs an export input")
            qi.update(gaussian_dims=export_config["feature_dims"], param_dims=export_config["param_dims"])
        base = OCCUPANCY_PRESETS[self.preset]
        return dataclasses.replace(base, net=ModelConfig(**as_tuples(self.model)),
                                   interaction=InteractionConfig(**as_tuples(qi)))  # fmt: skip

    def loss_config(self) -> OccupancyLossConfig:
        return OccupancyLossConfig(**self.loss)

    def total_steps(self, num_samples: int) -> int:
        return self.steps if self.steps > 0 else math.ceil(self.epochs * num_samples / self.batch_size)


# -- data ------------------------------------------------------------------------------------------------------


class OccupancySamples(Dataset):
    """Samples of a split (a subset of its positions) addressed by (epoch, i), with their exported queries.

    Items: images (N,H,W,3) uint8, intrinsics, cam2lidar, occupancy (X,Y,Z) uint8, token, flipped, and
    "queries" (the export's kept Gaussians of the same view) when `exported` is given.
    """

    def __init__(self, dataset: ShardDataset, positions: list[int], exported: ExportedQueries | None = None):
        self.dataset, self.positions, self.exported = dataset, positions, exported

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, key) -> dict:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        self.dataset.set_epoch(epoch)
        position = self.positions[i]
        item = self.dataset[position]
        if "occupancy" not in item:
            raise KeyError(f"{self.dataset.root}: sample {item['token']} has no occupancy labels")
        if self.exported is not None:
            row = self.dataset.rows[position]
            item["queries"] = self.exported.sample(row["shard"], row["row"], item["flipped"], item["token"])
        return item

    def collate(self, items: list[dict]) -> dict:
        """images (B,N,H,W,3), intrinsics, cam2lidar (float32), occupancy (B,X,Y,Z), tokens; "pretrained"
        (PretrainedQueries padded to the batch) with an export."""
        batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "intrinsics", "cam2lidar", "occupancy")}
        batch["intrinsics"], batch["cam2lidar"] = batch["intrinsics"].float(), batch["cam2lidar"].float()
        batch["tokens"] = [it["token"] for it in items]
        if self.exported is not None:
            batch["pretrained"] = self.exported.batch([it["queries"] for it in items])
        return batch


def _to(batch: dict, device) -> dict:
    out = {}
    for k, v in batch.items():
        out[k] = v.to(device, non_blocking=True) if isinstance(v, Tensor) else v
    if "pretrained" in batch:
        out["pretrained"] = batch["pretrained"].to(device)
    return out


# -- the loop --------------------------------------------------------------------------------------------------


def build_model(cfg: FinetuneConfig, export_root: str | Path | None) -> OccupancyModel:
    """The occupancy model of `cfg.mode`, its backbone loaded as the mode says (module docstring)."""
    export_config = read_config(export_root) if export_root else None
    model = OccupancyModel(cfg.occupancy_config(export_config))
    if cfg.mode in LOADS_BACKBONE:
        if export_root is None:
            raise ValueError(f"finetune mode {cfg.mode!r} loads the pre-trained backbone: it needs an export input")
        path = Path(export_root) / BACKBONE
        model.load_backbone(torch.load(path, map_location="cpu", weights_only=True), str(path))
    elif cfg.backbone_weights:
        load_backbone(model.net.backbone, cfg.backbone_weights, "finetune_occupancy.backbone_weights")
    return model


def train(cfg: FinetuneConfig, data_root: str | Path, export_root: str | Path | None = None,
          log_dir: str | Path | None = None, env: WorkerEnv | None = None) -> dict | None:  # fmt: skip
    """Run (or resume) fine-tuning on one rank. Returns rank 0's summary (the last logged metrics, steps,
    labelled samples, median samples/s); None on the other ranks."""
    env = env or WorkerEnv()
    rank, world, device = env.rank, env.world_size, env.device
    if cfg.batch_size % world:
        raise ValueError(f"finetune.batch_size ({cfg.batch_size}) must be a multiple of the {world} workers")
    dataset = ShardDataset(data_root, split=cfg.split or None, flip_prob=cfg.flip_prob, seed=cfg.seed)
    positions = label_subset(len(dataset), cfg.label_fraction, cfg.label_seed)
    exported = ExportedQueries(export_root) if export_root and cfg.mode in USES_QUERIES else None
    samples = OccupancySamples(dataset, positions, exported)
    total = cfg.total_steps(len(samples))
    loss_cfg = cfg.loss_config()

    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    model = build_model(cfg, export_root).to(device)
    optimizer = build_optimizer(model, cfg.lr, cfg.weight_decay, cfg.backbone_lr_mult)
    schedule = Schedule(cfg.lr, cfg.warmup_steps, total, cfg.warmup_init_lr, cfg.min_lr_ratio)
    run_log = RunLog(log_dir) if rank == 0 and log_dir is not None else None
    if run_log:
        write_label_subset(log_dir, dataset, positions, cfg.label_fraction, cfg.label_seed)
    step, last = resume(env, model, optimizer, run_log)
    resumed_from = step
    model = env.wrap(model)
    model.train()
    sampler = StepBatches(len(samples), rank, world, cfg.batch_size // world, cfg.seed, step)
    batches = iter(DataLoader(samples, batch_sampler=sampler, collate_fn=samples.collate,
                              num_workers=cfg.loader_workers, persistent_workers=cfg.loader_workers > 0))  # fmt: skip
    step_log = StepLog(cfg.batch_size, len(samples), resumed_from)
    while step < total:
        t0 = time.perf_counter()
        batch = _to(next(batches), device)
        torch.manual_seed(step_seed(cfg.seed, rank, step))  # dropout: a function of (seed, rank, step)
        lr = schedule(step)
        set_lr(optimizer, lr)
        images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
        out = model(images, intrinsics, batch["cam2lidar"], batch.get("pretrained"))
        loss = occupancy_loss(out.logits, batch["occupancy"], loss_cfg)
        optimizer.zero_grad(set_to_none=True)
        loss["loss"].backward()
        grad_norm = clip_gradients(model.parameters(), cfg.clip_grad_norm)
        optimizer.step()
        step += 1

        checkpointing = step % cfg.checkpoint_every == 0 or step == total
        if step % cfg.log_every == 0 or checkpointing:
            metric = OccupancyMetric()
            metric.update(out.logits.detach().argmax(-1), batch["occupancy"])
            scores = metric.compute()
            values = {"loss": loss["loss"].item(), "ce": loss["ce"].item(), "lovasz": loss["lovasz"].item(),
                      "grad_norm": float(grad_norm), "batch_iou": scores["iou"],
                      "batch_miou_present": scores["miou_present"]}  # fmt: skip
            seconds = time.perf_counter() - t0
            values = mean_over_ranks(values, world, device)
            last = step_log.record(step, lr, values, seconds)
            if run_log:
                run_log.write(last)
                log.info("finetune[%s] step %d/%d loss %s batch IoU %s mIoU (present classes) %s", cfg.mode, step,
                         total, last["loss"], last["batch_iou"], last["batch_miou_present"])  # fmt: skip
        if checkpointing:
            checkpoint(env, run_log, model, optimizer, schedule, step, cfg.seed, last)
    if rank != 0:
        return None
    return dict(last, steps=total, resumed_from=resumed_from, world_size=world, labelled=len(positions),
                **step_log.median())


# -- Ray Train -------------------------------------------------------------------------------------------------


def train_worker(config: dict) -> dict | None:
    """Ray Train's function on every worker. config: {"finetune": FinetuneConfig fields, "data" / "export": the
    dataset / export folder, or zero-argument callables returning them on the worker's machine (export may be
    None), "log_dir": rank 0's live folder or None, "threads": torch threads per worker or None}."""
    cfg = FinetuneConfig(**config["finetune"])
    with ray_worker_env(config) as env:
        return train(cfg, local(config["data"]), local(config["export"]), config.get("log_dir"), env)


def fit(cfg: FinetuneConfig, data: str | Path | Callable[[], str], export: str | Path | Callable[[], str] | None,
        out: str | Path, *, scaling_config, storage_path: str, storage_filesystem=None, failure_config=None,
        name: str = "finetune_occupancy", threads: int | None = None) -> dict:  # fmt: skip
    """Run `train_worker` under a TorchTrainer and write into the local folder `out`: model.pt (the final
    OccupancyModel's state dict), config.json ({"finetune": the config, "occupancy": the OccupancyConfig}),
    metrics.jsonl, labelled_samples.json. Same resume rule as sqs.train.pretrain.fit. Returns rank 0's summary."""
    state, summary = launch(train_worker, {"finetune": dataclasses.asdict(cfg), "data": data, "export": export},
                            out, scaling_config=scaling_config, storage_path=storage_path,
                            storage_filesystem=storage_filesystem, failure_config=failure_config, name=name,
                            threads=threads)  # fmt: skip
    write_output(out, state["model"], cfg, local(export),
                 world_size=scaling_config.num_workers, use_gpu=scaling_config.use_gpu)  # fmt: skip
    return summary


def write_output(out: str | Path, model_state: dict, cfg: FinetuneConfig, export_root: str | Path | None,
                 **extra) -> None:  # fmt: skip
    """model.pt (the state dict) and config.json ({"finetune": cfg, "occupancy": the OccupancyConfig, **extra}):
    what `read_finetuned` and the evaluate stage read."""
    out = Path(out)
    torch.save(model_state, out / "model.pt")
    occupancy = cfg.occupancy_config(read_config(export_root) if export_root else None)
    config = {"finetune": dataclasses.asdict(cfg), "occupancy": dataclasses.asdict(occupancy), **extra}
    (out / "config.json").write_text(json.dumps(config, indent=2))


# -- evaluation ------------------------------------------------------------------------------------------------


def read_finetuned(folder: str | Path) -> tuple[OccupancyModel, FinetuneConfig]:
    """A fine-tune output folder -> (the model with its weights, its FinetuneConfig)."""
    folder = Path(folder)
    for name in ("model.pt", "config.json"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder}: no {name}; expected a finetune_occupancy output folder")
    raw = json.loads((folder / "config.json").read_text())
    cfg = FinetuneConfig(**raw["finetune"])
    occ = raw["occupancy"]
    occupancy = OccupancyConfig(net=ModelConfig(**as_tuples(occ["net"])),
                                interaction=InteractionConfig(**as_tuples(occ["interaction"])),
                                empty_scalar_init=occ["empty_scalar_init"],
                                pairs_per_chunk=occ["pairs_per_chunk"])  # fmt: skip
    model = OccupancyModel(occupancy)
    model.load_state_dict(torch.load(folder / "model.pt", map_location="cpu", weights_only=True))
    return model, cfg


@torch.no_grad()
def evaluate(finetune_dir: str | Path, data_root: str | Path, export_root: str | Path | None = None,
             split: str | None = "val", device: str | torch.device | None = None,
             max_samples: int = 0) -> OccupancyMetric:  # fmt: skip
    """Run a fine-tuned model over `split` (no flip, the training input size) and accumulate the metric.
    `max_samples` > 0 evaluates only the first ones (a quick look)."""
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, cfg = read_finetuned(finetune_dir)
    model.to(device).eval()
    uses_queries = bool(model.placement)
    if uses_queries and export_root is None:
        raise ValueError(f"{finetune_dir}: the model uses the query interaction; evaluation needs the export input")
    dataset = ShardDataset(data_root, split=split or None)
    positions = list(range(len(dataset)))[: max_samples or None]
    samples = OccupancySamples(dataset, positions, ExportedQueries(export_root) if uses_queries else None)
    metric = OccupancyMetric()
    for i in range(len(samples)):
        batch = _to(samples.collate([samples[i]]), device)
        images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], cfg.input_size)
        out = model(images, intrinsics, batch["cam2lidar"], batch.get("pretrained"))
        metric.update(out.logits.argmax(-1), batch["occupancy"])
    return metric
