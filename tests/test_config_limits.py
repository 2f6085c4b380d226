"""Model and training values that pass a type check but cannot run are refused when the pipeline loads, in one
line naming the field (issue 32, item 6): renderer backends and ResNet depths the code has, counts with a bound,
and a step whose memory floor (sqs/train/memory_floor.py) no GPU holds."""

import dataclasses
from pathlib import Path

import pytest

from sqs.config import PipelineError
from sqs.model.pretrainer_config import ModelConfig
from sqs.pipeline import graph
from sqs.train import finetune_occupancy_config, pretrain_config
from sqs.train.memory_floor import MEMORY_LIMIT_BYTES, check_step_floor, step_floor
from sqs.train.recipe import MAX_STEPS

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "pipelines" / "demo.toml"


def _refusal(setting: str) -> str:
    """The one line graph.load refuses demo.toml with `setting` in (what `sqs status|run` prints, exit 2)."""
    with pytest.raises(PipelineError) as e:
        graph.load(DEMO, [setting])
    message = str(e.value)
    assert len(message.splitlines()) == 1 and message.startswith(f"{DEMO}: "), message
    return message


REFUSED = {
    "backend": ("pretrain.loss.backend=bogus",
                "stages.pretrain.loss.backend: expected one of 'auto', 'torch', 'gsplat', 'dense', got 'bogus'"),
    "depth": ("pretrain.model.depth=7", "stages.pretrain.model.depth: expected one of 18, 34, 50, 101, got 7"),
    "detector depth": ("finetune_detection.model.depth=152",
                       "finetune_detection.variant.scratch.model.depth: expected one of 18, 34, 50, 101, got 152"),
    "occupancy depth": ("finetune_occupancy.model.depth=7",
                        "model.depth: expected one of 18, 34, 50, 101, got 7"),
    "num_gaussians": ("pretrain.model.num_gaussians=1000000000",
                      "stages.pretrain.model.num_gaussians: 1000000000 is out of range (expected a finite number > 0 "
                      "and <= 1000000)"),
    "num_gaussians as 1e9": ("pretrain.model.num_gaussians=1e9",
                             "stages.pretrain.model.num_gaussians: expected an integer, got 1000000000.0"),
    "steps": ("pretrain.steps=1000000000000",
              "stages.pretrain.steps: 1000000000000 is out of range (expected a finite number >= 0 and <= 10000000)"),
    "epochs": ("pretrain.epochs=1e12", "stages.pretrain.epochs: 1000000000000.0 is out of range"),
    "fine-tuning steps": ("finetune_occupancy.steps=1000000000000", "steps: 1000000000000 is out of range"),
    "sh_degree": ("pretrain.model.sh_degree=4", "stages.pretrain.model.sh_degree: 4 is out of range (expected a "
                                                "finite number >= 0 and <= 3)"),
    "frozen_stages": ("pretrain.model.frozen_stages=5", "stages.pretrain.model.frozen_stages: 5 is out of range"),
    "num_layers": ("pretrain.model.num_layers=1000", "stages.pretrain.model.num_layers: 1000 is out of range"),
    "DCN on a basic-block ResNet": ("pretrain.model.dcn_stages=[false,false,true,true]",
                                    "stages.pretrain.model: dcn_stages: deformable convolutions need a bottleneck "
                                    "ResNet (depth 50 or 101), not depth 18"),
    "strides that do not double": ("pretrain.model.fpn_strides=[4,16]",
                                   "stages.pretrain.model: fpn_strides: expected doubling strides starting at one of "
                                   "(4, 8, 16, 32)"),
    "render size": ("pretrain.loss.render_size=[20000,10]", "stages.pretrain.loss.render_size: (20000, 10) is out "
                                                            "of range (expected a finite number > 0 and <= 16384)"),
    "input size": ("pretrain.input_size=[128,100000]", "stages.pretrain.input_size: (128, 100000) is out of range"),
    "a step no GPU holds": ("pretrain.model={num_gaussians=1000000,num_layers=64,embed_dims=256}",
                            "stages.pretrain: pretrain: one sample of a step holds at least 2,580 GiB, more than the "
                            "192 GiB of the largest GPU; most of it is the deformable attention's samples (2,397 GiB), "
                            "set by pretrain.model.sampling_chunk, pretrain.model.num_gaussians, "
                            "pretrain.model.num_layers"),
    "an occupancy step no GPU holds": ("finetune_occupancy.model={num_gaussians=1000000,num_layers=64,"
                                       "embed_dims=256}",
                                       "finetune_occupancy: one sample of a step holds at least 2,580 GiB"),
}


@pytest.mark.parametrize("setting, said", REFUSED.values(), ids=REFUSED.keys())
def test_a_model_or_training_value_that_cannot_run_is_refused_at_load_in_one_line(setting, said):
    message = _refusal(setting)
    assert said in message, message


@pytest.mark.parametrize("setting", [
    "pretrain.loss.backend=torch", "pretrain.loss.backend=dense", "pretrain.model.depth=34",
    "pretrain.model.num_gaussians=1000000", "pretrain.steps=10000000", "pretrain.model.sh_degree=0",
    "pretrain.model={depth=50,dcn_stages=[false,false,true,true],fpn_strides=[8,16,32,64]}",
    # as many Gaussians and layers, chunked: one chunk's samples at a time
    "pretrain.model={num_gaussians=1000000,num_layers=64,embed_dims=256,sampling_chunk=4096}",
])
def test_the_values_at_the_limits_load(setting):
    graph.load(DEMO, [setting])


def test_the_loss_names_exactly_the_renderers_backends():
    from sqs.model.splat.render import BACKENDS
    from sqs.train.reconstruction_loss_config import BACKENDS as CONFIG_BACKENDS

    assert CONFIG_BACKENDS == BACKENDS


def test_the_model_config_knows_exactly_the_backbones_depths_and_strides():
    from sqs.model.backbone import ARCHITECTURES
    from sqs.model.fpn import BACKBONE_STRIDES
    from sqs.model import pretrainer_config

    assert set(pretrainer_config.DEPTHS) == set(ARCHITECTURES)
    assert pretrainer_config.BACKBONE_STRIDES == BACKBONE_STRIDES


def test_every_preset_is_far_within_the_floor():
    """The presets were built (and checked) on import; each pre-training and occupancy one is under a fiftieth of
    the limit."""
    for name, preset in pretrain_config.PRESETS.items():
        assert sum(step_floor(preset.model, preset.input_size, preset.loss.render_size).values()) < \
            MEMORY_LIMIT_BYTES / 50, name
    for name, preset in finetune_occupancy_config.PRESETS.items():
        assert sum(step_floor(preset.model, preset.input_size).values()) < MEMORY_LIMIT_BYTES / 50, name


def test_the_floor_of_the_paper_pretraining_counts_its_parts():
    """By hand: 6 cameras of 864 x 1600, K = 25,600, P = 9, 4 levels, D = 128, 2 layers, FFN 512, 432 x 800 renders."""
    paper = pretrain_config.PRESETS["paper"]
    floor = step_floor(paper.model, paper.input_size, paper.loss.render_size)
    assert floor["images"] == 4 * 6 * 864 * 1600 * 3
    assert floor["stem"] == 4 * 6 * 432 * 800 * 64
    assert floor["samples"] == int(4 * 25_600 * 9 * 6 / 5.5 * 4 * 128 * 2)
    assert floor["gaussians"] == 4 * 25_600 * (256 + 512) * 2
    assert floor["renders"] == 4 * 6 * 432 * 800 * 5 * 2
    assert 1.7 < sum(floor.values()) / 2**30 < 1.8  # the module docstring's 1.8 GiB


def test_chunked_sampling_holds_one_chunk_of_samples_whatever_the_layers():
    model = ModelConfig(num_gaussians=100_000, num_layers=6)
    whole = step_floor(model, (256, 704))["samples"]
    chunked = step_floor(dataclasses.replace(model, sampling_chunk=10_000), (256, 704))["samples"]
    assert chunked * 60 == pytest.approx(whole, rel=1e-6)
    assert step_floor(dataclasses.replace(model, sampling_chunk=200_000), (256, 704))["samples"] == whole
    with pytest.raises(ValueError, match=r"^occ: one sample .* most of it is the backbone stem's activations .* set by "
                                         r"occ.input_size"):
        check_step_floor("occ", ModelConfig(num_gaussians=100), (16384, 16384 * 8))


def test_epochs_whose_steps_pass_the_bound_are_refused_once_the_samples_are_known():
    cfg = dataclasses.replace(pretrain_config.PRESETS["demo"], steps=0, epochs=10_000.0, batch_size=1)
    assert cfg.total_steps(1000) == 10_000_000 == MAX_STEPS
    with pytest.raises(ValueError, match=r"epochs: 10000 epochs of 1,001 samples at batch_size 1 are 10,010,000 "
                                         r"steps, more than 10,000,000"):
        cfg.total_steps(1001)
