"""Pipeline parameters are checked at load time, field by field, nested tables included, with ranges."""

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import pytest

from sqs.cli import main
from sqs.pipeline import graph
from sqs.config import FRACTION, INCREASING, POSITIVE, PipelineError, from_table

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "pipelines" / "smoke.toml"


@dataclass(frozen=True)
class Inner:
    width: Annotated[int, POSITIVE] = 8
    depth_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (1.0, 50.0)


@dataclass(frozen=True)
class Outer:
    lr: Annotated[float, POSITIVE] = 1e-3
    fraction: Annotated[float, FRACTION] = 1.0
    inner: Inner = field(default_factory=Inner)


def test_a_nested_table_applies_on_top_of_the_base_value_and_keeps_its_other_fields():
    base = Outer(lr=2e-4, inner=Inner(width=16, depth_range=(2.0, 40.0)))
    got = from_table(Outer, {"inner": {"width": 32}}, "p", base)
    assert got == Outer(lr=2e-4, inner=Inner(width=32, depth_range=(2.0, 40.0)))
    assert from_table(Outer, {"inner": {"width": 32}}, "p") == Outer(inner=Inner(width=32))


@pytest.mark.parametrize("table, where, expected", [
    ({"lr": -1}, "p.lr", "> 0"),
    ({"lr": float("nan")}, "p.lr", "finite"),
    ({"fraction": 0}, "p.fraction", "> 0 and <= 1"),
    ({"fraction": 1.5}, "p.fraction", "<= 1"),
    ({"inner": {"width": "many"}}, "p.inner.width", "expected an integer, got 'many'"),
    ({"inner": {"width": 33.5}}, "p.inner.width", "expected an integer, got 33.5"),
    ({"inner": {"width": 0}}, "p.inner.width", "0 is out of range"),
    ({"inner": {"depth_range": [50, 1]}}, "p.inner.depth_range", "strictly increasing"),
    ({"inner": {"depth_range": [1, 2, 3]}}, "p.inner.depth_range", "expected 2 values"),
    ({"inner": {"colour": 1}}, "p.inner.colour", "unknown field"),
    ({"inner": 3}, "p.inner", "expected a table"),
])
def test_a_bad_value_is_refused_naming_the_dotted_key_the_value_and_what_is_expected(table, where, expected):
    with pytest.raises(PipelineError) as e:
        from_table(Outer, table, "p")
    assert str(e.value).startswith(where + ":") and expected in str(e.value)


@pytest.mark.parametrize("override, key", [
    ("ingest.shard_size=0", "stages.ingest.shard_size"),
    ("ingest.depth_range=[50,1]", "stages.ingest.depth_range"),
    ("ingest.image_size=[0,352]", "stages.ingest.image_size"),
    ("synth.scenes=1.5", "stages.synth.scenes"),
    ("ingest.resources.num_cpus=-1", "stages.ingest.resources.num_cpus"),
    ("ingest.train.num_workers=0", "stages.ingest.train.num_workers"),
])
def test_bad_overrides_fail_at_load_naming_the_file_and_key(override, key):
    with pytest.raises(PipelineError, match=rf"smoke\.toml: {key}: "):
        graph.load(SMOKE, [override])


@pytest.mark.parametrize("override, key, expected", [
    ('pretrain.model.num_gaussians="many"', "stages.pretrain.model.num_gaussians", "expected an integer, got 'many'"),
    ("pretrain.model.embed_dims=33.5", "stages.pretrain.model.embed_dims", "expected an integer, got 33.5"),
    ("pretrain.lr=-1", "stages.pretrain.lr", "-1.0 is out of range"),
    ("pretrain.loss.depth_range=[5,1]", "stages.pretrain.loss.depth_range", "strictly increasing"),
    ('pretrain.model.backbone_style="tf"', "stages.pretrain.model.backbone_style",
     "expected one of 'pytorch', 'caffe'"),
    ("finetune_occupancy.label_fraction=1.5", "stages.finetune_occupancy.variant.scratch.label_fraction", "<= 1"),
    ("finetune_occupancy.interaction.k=0", "stages.finetune_occupancy.variant.scratch.interaction.k", "out of range"),
    ("finetune_detection.model.pc_range=[1,1,1,0,2,2]", "stages.finetune_detection.variant.scratch.model.pc_range",
     "each minimum below its maximum"),
    ("export.alpha_thresh=2", "stages.export.alpha_thresh", "<= 1"),
])
def test_the_training_stages_nested_tables_are_checked_at_load(override, key, expected):
    with pytest.raises(PipelineError) as e:
        graph.load(REPO / "pipelines" / "demo.toml", [override])
    assert f"demo.toml: {key}: " in str(e.value) and expected in str(e.value)


def test_a_nested_override_keeps_the_presets_other_fields():
    g = graph.load(REPO / "pipelines" / "demo.toml", ["pretrain.model.num_layers=3"])
    model = g.nodes["pretrain"].params["model"]
    assert model["num_layers"] == 3 and model["num_gaussians"] == 1000 and model["depth"] == 18


@pytest.mark.parametrize("verb", ["run", "stage", "status"])
def test_every_verb_that_reads_a_pipeline_exits_2_on_a_bad_value_before_anything_runs(verb, capsys, tmp_path):
    argv = {"run": ["run", str(SMOKE)], "stage": ["stage", "ingest", "-p", str(SMOKE)],
            "status": ["status", str(SMOKE)]}[verb]
    assert main(argv + ["--root", str(tmp_path), "--set", "ingest.depth_range=[50,1]"]) == 2
    err = capsys.readouterr().err
    assert "stages.ingest.depth_range: (50.0, 1.0) must be strictly increasing" in err
    assert not any(tmp_path.iterdir())  # nothing was computed or written

