"""Every pipeline file in pipelines/ loads and resolves into a stage graph (nothing runs)."""

from pathlib import Path

import pytest

from sqs.pipeline.graph import load

PIPELINES = sorted((Path(__file__).resolve().parents[1] / "pipelines").glob("*.toml"))


def test_there_are_the_documented_pipelines():
    names = {p.stem for p in PIPELINES}
    assert {"demo", "smoke", "nuscenes-occupancy", "nuscenes-detection", "ablation"} <= names


@pytest.mark.parametrize("path", PIPELINES, ids=lambda p: p.stem)
def test_pipeline_loads_and_resolves(path):
    graph = load(path)
    assert graph.nodes and all(node.key for node in graph.nodes.values())
    for node in graph.nodes.values():  # every input is a node of the graph, upstream of it
        order = list(graph.nodes)
        assert all(order.index(up) < order.index(node.id) for up in node.inputs.values())


def test_the_ablation_runs_each_table3_row_on_its_own_pretraining():
    graph = load(PIPELINES[[p.stem for p in PIPELINES].index("ablation")])
    evaluates = [n for n in graph.nodes.values() if n.kind == "evaluate_occupancy"]
    finetunes = [n for n in graph.nodes.values() if n.kind == "finetune_occupancy"]
    assert len(evaluates) == len(finetunes) == 13  # no branch crossed with an export it does not read
    by_label = {n.variant["finetune_occupancy"]: n for n in finetunes}
    assert by_label["model-a"].variant["pretrain"] == "rgb" and by_label["model-e"].variant["pretrain"] == "untrained"
    assert "export" not in by_label["baseline"].inputs
    fractions = {n.params["label_fraction"] for n in finetunes}
    assert fractions == {0.1, 0.25, 0.5, 1.0}
    report = graph.nodes["report"]
    assert sum(graph.nodes[up].kind == "evaluate_occupancy" for up in report.inputs.values()) == 13


def test_the_detection_pipeline_runs_both_table2_rows_with_eight_frames():
    from sqs.train.finetune_detection_config import DetectionFinetuneConfig

    graph = load(PIPELINES[[p.stem for p in PIPELINES].index("nuscenes-detection")])
    tunings = {n.id: n for n in graph.nodes.values() if n.kind == "finetune_detection"}
    assert set(tunings) == {"finetune_detection[scratch]", "finetune_detection[sqs]",
                            "finetune_detection_r101[scratch]", "finetune_detection_r101[sqs]"}  # fmt: skip
    for node in tunings.values():
        cfg = DetectionFinetuneConfig(**node.params)
        r101 = "r101" in node.id
        assert cfg.model.num_frames == 8 and cfg.augment.enabled
        assert (cfg.model.depth, cfg.model.num_queries, cfg.epochs) == ((101, 900, 24.0) if r101 else (50, 400, 36.0))
        assert cfg.augment.final_hw == ((512, 1408) if r101 else (256, 704))
        assert cfg.backbone_weights.endswith(".pth") and cfg.backbone_weights_ignore
        assert ("export" in " ".join(node.inputs)) == node.id.endswith("[sqs]")
    for name in ("ingest", "ingest_r101"):  # the frames the 8-frame detector reads, stored once
        assert graph.nodes[name].params["sweeps"] and graph.nodes[name].params["image_codec"] == "jpeg"
