"""The one training loop (sqs/train/loop.py): a toy third head of a few lines trains through it; a non-finite
loss term fails the run by step, term and sample, or is skipped and counted with skip_nonfinite; weights that
are not finite are never checkpointed; NaN is logged as NaN."""

import dataclasses
import json
import math

import pytest
import torch
from torch import nn

from sqs.data.dataset import ShardDataset
from sqs.train import loop
from sqs.train.checkpoint import save_and_report
from sqs.train.nonfinite import NonFiniteError
from sqs.train.pretrain import ReconstructionSamples, train
from sqs.train.pretrain_config import PRESETS as PRETRAIN_PRESETS
from sqs.train.pretrain_config import PretrainConfig
from sqs.train.recipe import Recipe
from sqs.train.run_log import METRICS
from sqs.train.worker_env import WorkerEnv

# The recipe fields of the demo pre-training, shortened: 20 steps of one sample, no flips, log every step.
RECIPE = Recipe(**{f.name: getattr(PRETRAIN_PRESETS["demo"], f.name) for f in dataclasses.fields(Recipe)})
RECIPE = dataclasses.replace(RECIPE, steps=20, batch_size=1, lr=1e-2, warmup_steps=0, flip_prob=0.0,
                             checkpoint_every=100)  # fmt: skip


class MeanDepth(loop.Head):
    """A toy third head: each camera's mean LiDAR depth (metres) regressed from its image."""

    name = "toy_mean_depth"

    def build(self, cfg, export_dir):
        return nn.Sequential(nn.Conv2d(3, 8, 5, stride=4), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten(),
                             nn.Linear(8, 1)), {}  # fmt: skip

    def samples(self, cfg, dataset, positions, export_dir, model):
        return ReconstructionSamples(dataset, positions)

    def losses(self, cfg, model):
        def step(model, batch):
            depth = batch["depth"].flatten(0, 1).float()
            target = depth.sum((1, 2)) / (depth > 0).sum((1, 2)).clamp_min(1)
            pred = model(batch["images"].flatten(0, 1).permute(0, 3, 1, 2).float() / 255).squeeze(-1) * 10
            return {"loss": (pred - target).abs().mean()}, pred

        return step


class NaNAt(MeanDepth):
    """The toy head with its loss made NaN in the given steps (1-based)."""

    def __init__(self, *steps: int):
        self.nan_steps, self.calls = steps, 0

    def losses(self, cfg, model):
        inner = super().losses(cfg, model)

        def step(model, batch):
            terms, out = inner(model, batch)
            self.calls += 1
            return ({"loss": terms["loss"] * float("nan")} if self.calls in self.nan_steps else terms), out

        return step


@pytest.fixture
def sample(one_keyframe_dataset):
    return one_keyframe_dataset


def lines(folder) -> list[dict]:
    return [json.loads(line) for line in (folder / METRICS).read_text().splitlines()]


def test_a_toy_third_head_trains_through_the_shared_loop(sample, tmp_path):
    summary = loop.train(MeanDepth(), RECIPE, sample, None, tmp_path)
    losses = [line["loss"] for line in lines(tmp_path)]
    assert len(losses) == 20 and summary["step"] == 20 and summary["nonfinite_steps"] == 0
    assert losses[-1] < 0.5 * losses[0], losses
    assert (tmp_path / "labelled_samples.json").is_file()


def test_a_nan_loss_fails_the_run_naming_the_step_the_term_and_the_samples(sample, tmp_path):
    token = ShardDataset(sample).rows[0]["token"]
    with pytest.raises(NonFiniteError, match=rf"toy_mean_depth: step 3: non-finite loss = nan, grad_norm = nan; "
                                             rf"batch samples \['{token}'\]"):  # fmt: skip
        loop.train(NaNAt(3), RECIPE, sample, None, tmp_path)
    assert [line["step"] for line in lines(tmp_path)] == [1, 2]  # nothing after the failing step


def test_skip_nonfinite_skips_and_counts_the_step_and_logs_nan_as_nan(sample, tmp_path):
    cfg = dataclasses.replace(RECIPE, steps=5, skip_nonfinite=1)
    summary = loop.train(NaNAt(3), cfg, sample, None, tmp_path)
    assert summary["step"] == 5 and summary["nonfinite_steps"] == 1
    logged = lines(tmp_path)
    assert [line["nonfinite_steps"] for line in logged] == [0, 0, 1, 1, 1]
    assert math.isnan(logged[2]["loss"]) and '"loss": NaN' in (tmp_path / METRICS).read_text().splitlines()[2]
    assert all(math.isfinite(line["loss"]) for i, line in enumerate(logged) if i != 2)  # the weights stayed finite
    with pytest.raises(NonFiniteError, match=r"step 4: .*skip_nonfinite = 1 steps allowed, 1 skipped"):
        loop.train(NaNAt(2, 4), cfg, sample, None, tmp_path / "twice")  # a second one is past the budget


def test_pretraining_fails_on_a_nan_loss_by_name(sample, tmp_path, monkeypatch):
    from sqs.train import pretrain

    cfg = PretrainConfig(preset="demo", steps=3, batch_size=1, input_size=(64, 176), warmup_steps=1,
                         model={"num_gaussians": 50, "embed_dims": 32, "ffn_dims": 64}, loss={"render_size": (16, 44)})
    real, calls = pretrain.reconstruction_loss, []

    def poisoned(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append(1)
        return dataclasses.replace(out, rgb=out.rgb * float("inf")) if len(calls) == 2 else out

    monkeypatch.setattr(pretrain, "reconstruction_loss", poisoned)
    with pytest.raises(NonFiniteError, match=r"pretrain: step 2: non-finite rgb = inf"):
        train(cfg, sample, tmp_path)


def test_weights_that_are_not_finite_are_never_checkpointed(tmp_path):
    model = nn.Linear(2, 2)
    with torch.no_grad():
        model.weight[0, 0] = float("nan")
    reported = []
    with pytest.raises(NonFiniteError, match="weight weight holds non-finite values"):
        save_and_report(WorkerEnv(report=lambda m, f: reported.append(f)), None, model,
                        torch.optim.AdamW(model.parameters()), None, 1, 0, {})  # fmt: skip
    assert reported == []


def test_training_writes_tensorboard_events_beside_its_metrics(sample, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    loop.train(MeanDepth(), dataclasses.replace(RECIPE, steps=3), sample, None, tmp_path)
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1  # in the folder of metrics.jsonl
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    losses = events.Scalars("loss")
    assert [e.step for e in losses] == [1, 2, 3]
    assert [e.value for e in losses] == pytest.approx([line["loss"] for line in lines(tmp_path)], rel=1e-6)
    assert {"lr", "grad_norm", "nonfinite_steps"} <= set(events.Tags()["scalars"])


def test_without_tensorboard_one_line_says_so_and_training_goes_on(sample, tmp_path, monkeypatch, caplog):
    import builtins
    import logging

    from sqs.train import run_log

    real_import = builtins.__import__

    def without_tensorboard(name, *args, **kwargs):
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_tensorboard)
    monkeypatch.setattr(run_log, "_SAID_NO_TENSORBOARD", False)
    with caplog.at_level(logging.INFO, logger="sqs.train.run_log"):
        loop.train(MeanDepth(), dataclasses.replace(RECIPE, steps=2), sample, None, tmp_path / "a")
        loop.train(MeanDepth(), dataclasses.replace(RECIPE, steps=2), sample, None, tmp_path / "b")
    said = [r.getMessage() for r in caplog.records if "tensorboard" in r.getMessage()]
    assert len(said) == 1 and "not installed" in said[0]
    assert len(lines(tmp_path / "b")) == 2 and not list((tmp_path / "b").glob("events.out.tfevents.*"))
