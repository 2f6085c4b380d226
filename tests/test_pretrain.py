"""SQS pre-training: schedule and optimiser, checkpoints and exact resume, an overfit run, and a 2-worker Ray
Train run that survives an injected worker failure."""

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sqs.model.backbone_weights import BackboneWeightsError, load_initial_weights
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS as MODEL_PRESETS
from sqs.train.checkpoint import STATE, read_checkpoint
from sqs.train.optim import Schedule, build_optimizer, clip_gradients, set_lr
from sqs.train.pretrain import fit, train
from sqs.train.pretrain_config import PretrainConfig
from sqs.train.run_log import METRICS, PREVIEWS
from sqs.train.step_batches import StepBatches
from sqs.train.worker_env import WorkerEnv

# A network small enough for CPU tests: a few hundred Gaussians in a 50 m box, D = 32, 32 x 88 renders.
TINY = dict(
    model={"num_gaussians": 300, "embed_dims": 32, "ffn_dims": 64, "pc_range": (-25, -25, -3, 25, 25, 5)},
    loss={"render_size": (32, 88)}, input_size=(64, 176), batch_size=1, warmup_steps=2, preview_cameras=2,
)  # fmt: skip


def tiny(**changes) -> PretrainConfig:
    fields = {**TINY, **changes}
    fields["model"] = {**TINY["model"], **changes.get("model", {})}
    fields["loss"] = {**TINY["loss"], **changes.get("loss", {})}
    return PretrainConfig(preset="demo", **fields)


@pytest.fixture
def sample(one_keyframe_dataset):
    return one_keyframe_dataset


def read_metrics(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / METRICS).read_text().splitlines()]


# -- optimiser, schedule, config ------------------------------------------------------------------------------


def test_schedule_warms_up_linearly_then_follows_a_cosine_to_its_floor():
    s = Schedule(peak_lr=2e-4, warmup_steps=500, total_steps=10_500, warmup_init_lr=1e-6, min_lr_ratio=0.1)
    assert s(0) == pytest.approx(1e-6)
    assert s(250) == pytest.approx(1e-6 + (2e-4 - 1e-6) / 2)
    assert s(500) == pytest.approx(2e-4)  # the warm-up ends at the peak
    middle = 500 + (10_500 - 1 - 500) / 2
    assert s(middle) == pytest.approx(0.5 * (2e-4 + 2e-5))  # half way down the cosine
    assert s(500 + (10_499 - 500) / 4) == pytest.approx(2e-5 + 0.5 * 1.8e-4 * (1 + math.cos(math.pi / 4)))
    assert s(10_499) == pytest.approx(2e-5) and s(20_000) == pytest.approx(2e-5)
    lrs = [s(i) for i in range(500, 10_500, 100)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert Schedule(1e-3, 0, 10)(0) == pytest.approx(1e-3)  # no warm-up: start at the peak


def test_the_backbone_trains_at_its_multiplier_and_frozen_parameters_are_left_out():
    cfg = tiny(model={"frozen_stages": 1}).model_config()
    model = SQSPretrainer(cfg)
    opt = build_optimizer(model, lr=2e-4, weight_decay=0.01, backbone_lr_mult=0.1)
    groups = {g["name"]: g for g in opt.param_groups}
    assert set(groups) == {"backbone", "rest"} and all(g["weight_decay"] == 0.01 for g in opt.param_groups)
    backbone = {id(p) for p in model.backbone.parameters() if p.requires_grad}
    assert {id(p) for p in groups["backbone"]["params"]} == backbone
    assert id(model.backbone.conv1.weight) not in backbone  # frozen stem
    assert sum(len(g["params"]) for g in opt.param_groups) == sum(p.requires_grad for p in model.parameters())
    set_lr(opt, 1e-3)
    assert groups["backbone"]["lr"] == pytest.approx(1e-4) and groups["rest"]["lr"] == pytest.approx(1e-3)


def test_clipping_scales_the_total_gradient_norm_down_to_the_limit():
    a, b = torch.zeros(3, requires_grad=True), torch.zeros(4, requires_grad=True)
    a.grad, b.grad = torch.full((3,), 3.0), torch.full((4,), 4.0)  # norm sqrt(27 + 64)
    norm = clip_gradients([a, b], max_norm=1.0)
    assert norm.item() == pytest.approx(math.sqrt(91))
    total = torch.cat([a.grad, b.grad]).norm().item()
    assert total == pytest.approx(1.0, rel=1e-5)
    assert clip_gradients([a, b], max_norm=10.0).item() == pytest.approx(1.0, rel=1e-5)  # under the limit: kept
    assert clip_gradients([a, b], max_norm=0).item() == pytest.approx(1.0, rel=1e-5)  # 0: off, norm reported


def test_presets_resolve_every_field_and_errors_name_it():
    paper = PretrainConfig(preset="paper", backbone_weights="random")
    assert paper.model == MODEL_PRESETS["paper"]
    assert (paper.model.depth, paper.model.num_gaussians) == (101, 25_600)
    assert paper.loss.render_size == (432, 800) and paper.input_size == (864, 1600)
    assert (paper.epochs, paper.batch_size, paper.lr, paper.warmup_steps) == (20.0, 8, 2e-4, 500)
    assert paper.total_steps(28_130) == math.ceil(20 * 28_130 / 8)
    demo = PretrainConfig(steps=50, model={"num_gaussians": 100}, loss={"objective": "rgb"})
    assert demo.model.depth == 18 and demo.model.num_gaussians == 100 and demo.steps == 50
    assert demo.loss.render_size == (64, 176) and demo.loss.objective == "rgb"
    again = PretrainConfig(**dataclass_dict(demo))  # the resolved fields (the stage's cache key) are a fixed point
    assert dataclass_dict(again) == dataclass_dict(demo)
    with pytest.raises(ValueError, match=r"pretrain\.model\.num_gausians: unknown ModelConfig field"):
        PretrainConfig(model={"num_gausians": 10})
    with pytest.raises(ValueError, match=r"pretrain\.preset"):
        PretrainConfig(preset="huge")
    with pytest.raises(ValueError, match=r"fail_at_step \(2\) must come after the first checkpoint"):
        PretrainConfig(fail_at_step=2, checkpoint_every=5)


def dataclass_dict(obj) -> dict:
    return dataclasses.asdict(obj)


def test_each_rank_reads_its_share_and_a_resumed_sampler_continues_the_stream():
    ranks = [StepBatches(5, rank, 2, per_rank=2, seed=3) for rank in range(2)]
    first = [next(iter(r)) for r in ranks]
    assert {i for _, i in first[0]}.isdisjoint({i for _, i in first[1]})  # an epoch is split between ranks
    stream = iter(StepBatches(5, 1, 2, per_rank=2, seed=3))
    steps = [next(stream) for _ in range(4)]
    assert [e for batch in steps for e, _ in batch] == [0, 0, 0, 1, 1, 1, 2, 2]  # 3 samples per rank per epoch
    assert next(iter(StepBatches(5, 1, 2, per_rank=2, seed=3, start_step=2))) == steps[2]


def test_backbone_weights_load_from_a_torchvision_state_dict(tmp_path):
    source = SQSPretrainer(tiny().model_config()).backbone
    path = tmp_path / "r18.pth"
    torch.save({**source.state_dict(), "fc.weight": torch.zeros(10, 512), "fc.bias": torch.zeros(10)}, path)
    target = SQSPretrainer(tiny().model_config()).backbone
    load_initial_weights(target, tiny(backbone_weights=str(path)), "pretrain")  # the demo: torchvision, fc.* ignored
    assert torch.equal(target.conv1.weight, source.conv1.weight)
    torch.save({"conv1.weight": torch.zeros(3), "fc.bias": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(BackboneWeightsError, match=r"pretrain\.backbone_weights .*bad\.pth.*conv1\.weight \(3,\)"):
        load_initial_weights(target, tiny(backbone_weights=str(tmp_path / "bad.pth")), "pretrain")


# -- checkpoints and resume -----------------------------------------------------------------------------------


def test_a_checkpoint_loads_with_weights_only_and_resuming_repeats_the_uninterrupted_run(sample, tmp_path):
    cfg = tiny(steps=3, checkpoint_every=2, flip_prob=0.5)  # dropout and flips on: the RNG must line up too
    saved = {}

    def keep(tag):
        def report(metrics, folder):
            saved[tag, metrics["step"]] = shutil.copytree(folder, tmp_path / f"{tag}{metrics['step']}")

        return report

    whole = train(cfg, sample, tmp_path / "whole", WorkerEnv(report=keep("whole")))
    assert sorted(saved) == [("whole", 2), ("whole", 3)] and whole["step"] == 3
    state = torch.load(saved["whole", 2] / STATE, map_location="cpu", weights_only=True)  # plain data only
    assert state["step"] == 2 and state["seed"] == cfg.seed and state["schedule"]["total_steps"] == 3
    assert {"model", "optimizer", "metrics"} <= set(state) and state["metrics"]["step"] == 2
    assert read_metrics(saved["whole", 2])[-1]["step"] == 2  # the metric lines so far travel with the checkpoint

    env = WorkerEnv(checkpoint=str(saved["whole", 2]), report=keep("resumed"))
    loading = dataclasses.replace(cfg, loader_workers=1)  # a DataLoader process must not change a thing
    resumed = train(loading, sample, tmp_path / "resumed", env)
    assert resumed["resumed_from"] == 2 and resumed["step"] == 3
    lines = read_metrics(tmp_path / "resumed")
    assert [line["step"] for line in lines] == [1, 2, 3]  # steps 1-2 restored from the checkpoint, 3 computed
    assert resumed["loss"] == pytest.approx(whole["loss"], rel=1e-6, abs=1e-8)
    assert resumed["psnr"] == pytest.approx(whole["psnr"], rel=1e-6)
    a, b = (read_checkpoint(saved[tag, 3])["model"] for tag in ("whole", "resumed"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # the same weights, bit for bit


# -- learning --------------------------------------------------------------------------------------------------


def test_overfits_one_synthetic_sample(sample, tmp_path):
    """Loss falls and PSNR rises by at least 5 dB in 120 CPU steps on one 6-camera sample (frozen backbone,
    RGB objective, no dropout or flips: a capacity check of decoder + renderer + optimiser)."""
    cfg = tiny(model={"num_gaussians": 400, "frozen_stages": 4, "attn_drop": 0.0, "ffn_drop": 0.0},
               loss={"objective": "rgb"}, steps=120, lr=5e-3, warmup_steps=5, min_lr_ratio=0.5, flip_prob=0.0,
               checkpoint_every=1000, preview_every=60)  # fmt: skip
    summary = train(cfg, sample, tmp_path)
    lines = read_metrics(tmp_path)
    assert [line["step"] for line in lines] == list(range(1, 121))
    first, last = lines[0], lines[-1]
    assert last["loss"] < 0.6 * first["loss"], (first, last)
    assert last["psnr"] > first["psnr"] + 5.0, (first, last)
    assert summary["samples_per_s"] > 0 and summary["psnr"] == last["psnr"]
    assert {"rgb", "depth", "depth_abs_rel", "lr", "grad_norm", "step_s"} <= set(last)
    import cv2

    previews = sorted((tmp_path / PREVIEWS).glob("*.png"))
    assert [p.name for p in previews] == ["step_000060.png", "step_000120.png"]
    picture = cv2.imread(str(previews[-1]))
    zoom = 2  # 88 px tiles are enlarged to at least 176 px
    assert picture.shape == (2 * 32 * zoom, 4 * 88 * zoom, 3)  # 2 cameras x (input | RGB | LiDAR | depth)


# -- Ray Train -------------------------------------------------------------------------------------------------


def test_two_workers_resume_from_the_checkpoint_after_a_worker_failure(ray_session, sample, tmp_path):
    from ray.train import FailureConfig, ScalingConfig

    # Depth only: the colour head gets no gradient, which DDP has to be told (find_unused_parameters).
    cfg = tiny(steps=4, batch_size=2, checkpoint_every=2, preview_every=2, fail_at_step=3,
               model={"num_gaussians": 100}, loss={"render_size": (16, 44), "objective": "depth"})  # fmt: skip
    out = tmp_path / "out"
    summary = fit(cfg, str(sample), out, scaling_config=ScalingConfig(num_workers=2, resources_per_worker={"CPU": 1}),
                  failure_config=FailureConfig(max_failures=1, controller_failure_limit=0),
                  storage_path=str(tmp_path / "work"))  # fmt: skip
    # Rank 1 failed before step 3; the new worker group restarted from the step-2 checkpoint and finished.
    assert summary["resumed_from"] == 2 and summary["step"] == 4 and summary["world_size"] == 2
    lines = read_metrics(out)
    assert [line["step"] for line in lines] == [1, 2, 3, 4]  # each step once, from the attempt that counts
    assert [line["resumed_from"] for line in lines] == [0, 0, 2, 2]
    state = torch.load(out / "model.pt", map_location="cpu", weights_only=True)
    model = SQSPretrainer(cfg.model_config())
    model.load_state_dict(state)  # the exported weights are the model's plain state dict
    config = json.loads((out / "config.json").read_text())
    assert config["world_size"] == 2 and config["pretrain"]["fail_at_step"] == 3
    assert sorted(p.name for p in (out / PREVIEWS).glob("*.png")) == ["step_000002.png", "step_000004.png"]
    assert np.isfinite(summary["loss"])

    # A rerun on the same storage (a pipeline rerun after the stage failed later on) finds the finished run's
    # last checkpoint, trains nothing more and writes the same outputs.
    again = fit(cfg, str(sample), tmp_path / "again", scaling_config=ScalingConfig(num_workers=1),
                failure_config=FailureConfig(controller_failure_limit=0),
                storage_path=str(tmp_path / "work"))  # fmt: skip
    assert again["resumed_from"] == 4 and again["step"] == 4 and again["loss"] == summary["loss"]
    assert read_metrics(tmp_path / "again") == lines
