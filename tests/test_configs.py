"""The stages' parameter classes: loading them imports no torch, and the literal defaults of the torch-free
config modules equal the constants of the modules they configure."""

import subprocess
import sys


def test_the_stage_parameter_classes_import_no_torch():
    code = "import sys, sqs.pipeline.stages; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_config_defaults_equal_the_constants_they_name():
    from sqs.model.deformable import FIXED_KEY_POINTS
    from sqs.model.detector_config import DetectorConfig
    from sqs.model.fpn import PAPER_STRIDES
    from sqs.model.interaction import param_dims
    from sqs.model.interaction_config import InteractionConfig
    from sqs.model.occupancy_model import NUM_SEMANTIC_CLASSES
    from sqs.model.pretrainer_config import ModelConfig
    from sqs.train.finetune_occupancy_config import LAYOUT

    assert ModelConfig().fixed_points == FIXED_KEY_POINTS and ModelConfig().fpn_strides == PAPER_STRIDES
    assert DetectorConfig().fpn_strides == PAPER_STRIDES and LAYOUT["num_semantics"] == NUM_SEMANTIC_CLASSES
    assert InteractionConfig().param_dims == param_dims(16)


def test_a_loader_that_builds_nested_tables_itself_starts_from_the_named_preset():
    import dataclasses

    from sqs.train.finetune_occupancy_config import PRESETS, OccupancyFinetuneConfig
    from sqs.config import preset_base
    from sqs.train.recipe import Recipe

    table = {"preset": "paper", "steps": 2, "model": {"num_gaussians": 100}, "backbone_weights": "random"}
    base = preset_base(OccupancyFinetuneConfig, table)
    assert base is PRESETS["paper"] and preset_base(OccupancyFinetuneConfig, {}) is PRESETS["demo"]
    assert preset_base(OccupancyFinetuneConfig, {"preset": "huge"}) is None and preset_base(Recipe, {}) is None
    # The table applied field by field on top of the preset gives what the constructor resolves.
    loaded = dataclasses.replace(base, steps=2, model=dataclasses.replace(base.model, num_gaussians=100),
                                 backbone_weights="random")
    assert loaded == OccupancyFinetuneConfig(**table)
    assert OccupancyFinetuneConfig(**dataclasses.asdict(loaded)) == loaded  # the resolved value is a fixed point
