"""`sqs config PIPELINE.toml STAGE`: every resolved parameter of a stage with where it came from."""

from pathlib import Path

from sqs.cli import main

DEMO = str(Path(__file__).resolve().parents[1] / "pipelines" / "demo.toml")


def section(out: str, node: str) -> list[str]:
    """The lines printed for one node."""
    return out.split(f"[{node}]")[1].split("\n[")[0].splitlines()


def test_config_shows_each_parameter_and_its_source(capsys):
    assert main(["config", DEMO, "finetune_occupancy", "--set", "finetune_occupancy.model.num_layers=3"]) == 0
    out = capsys.readouterr().out
    sqs = section(out, "finetune_occupancy[sqs]")
    assert "  lr = 0.005    (pipeline file)" in sqs  # the demo's peak for its 100 steps
    assert "  backbone_lr_mult = 0.1    (preset demo)" in sqs  # the paper's ratio: the demo preset's, in one hop
    assert "  steps = 100    (pipeline file)" in sqs and "  preset = \"demo\"    (pipeline file)" in sqs
    assert "  model.num_layers = 3    (--set)" in sqs and "  model.num_gaussians = 600    (pipeline file)" in sqs
    assert "  model.depth = 18    (preset demo)" in sqs and "  mode = \"\"    (default)" in sqs
    assert any(line.startswith("  interaction.k = 16") for line in sqs)
    assert "[finetune_occupancy[scratch]]" in out  # every branch of the stage


def test_config_of_a_stage_without_presets_and_of_a_missing_stage(capsys):
    assert main(["config", DEMO, "evaluate_occupancy[sqs]"]) == 0
    out = capsys.readouterr().out
    assert '  split = "val"    (pipeline file)' in out and "  max_samples = 0    (default)" in out
    assert main(["config", DEMO, "no_such_stage"]) == 2
    assert "no_such_stage" in capsys.readouterr().err
