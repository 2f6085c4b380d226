"""pipelines/nuscenes-ablation.toml resolves to Table 3's seven rows on a quarter of the training data and to
Fig. 4's label fractions on the full pre-training, each branch reading the pre-training and export it names."""

from pathlib import Path

import pytest

from sqs.pipeline.graph import load
from sqs.train.modes import loads_backbone, uses_queries

PIPELINE = Path(__file__).resolve().parents[1] / "pipelines" / "nuscenes-ablation.toml"
# row: (mode, pre-training objective or None, loads the pre-trained backbone, query interaction), paper Table 3
TABLE3 = {
    "baseline": ("scratch", None, False, False),
    "model-a": ("backbone", "rgb", True, False),
    "model-b": ("backbone", "depth", True, False),
    "model-c": ("backbone", "both", True, False),
    "model-d": ("queries", "both", False, True),
    "model-e": ("queries", "untrained", False, True),
    "sqs": ("sqs", "both", True, True),
}
OBJECTIVE = {"rgb": "rgb", "depth": "depth", "both": "both", "untrained": "both", "full": "both"}


@pytest.fixture(scope="module")
def graph():
    return load(PIPELINE)


def _finetunes(graph):
    return {n.variant["finetune_occupancy"]: n for n in graph.nodes.values() if n.kind == "finetune_occupancy"}


def test_pretraining_branches_are_the_objectives_on_a_quarter(graph):
    pre = {n.variant["pretrain"]: n for n in graph.nodes.values() if n.kind == "pretrain"}
    assert set(pre) == set(OBJECTIVE)
    for label, node in pre.items():
        p = node.params
        assert p["loss"]["objective"] == OBJECTIVE[label], label
        assert p["data_fraction"] == (1.0 if label == "full" else 0.25) and p["data_seed"] == 0
        assert p["model"]["depth"] == 101 and p["model"]["backbone_style"] == "caffe"
        assert tuple(p["model"]["dcn_stages"]) == (False, False, True, True)
        assert p["backbone_weights"].endswith("r101_dcn_fcos3d_pretrain.pth")
    assert pre["untrained"].params["steps"] == 1 and pre["untrained"].params["lr"] == 1e-12


def test_table3_rows_read_their_pretraining_and_export(graph):
    fine = _finetunes(graph)
    nodes = graph.nodes
    for label, (mode, objective, loads, interacts) in TABLE3.items():
        node = fine[label]
        assert node.params["mode"] == mode, label
        assert node.params["label_fraction"] == 0.25 and node.params["label_seed"] == 0  # the same quarter
        if objective is None:
            assert set(node.inputs) == {"ingest"}, label
        else:
            assert node.variant["pretrain"] == objective, label
            export = nodes[node.inputs["export"]]
            assert export.kind == "export" and export.variant["pretrain"] == objective, label
            assert nodes[node.inputs["pretrain"]].variant["pretrain"] == objective
    for label, (mode, _, loads, interacts) in TABLE3.items():  # the mode means the row's columns
        assert (loads_backbone(mode), uses_queries(mode)) == (loads, interacts), label


def test_fig4_fractions_on_the_full_pretraining(graph):
    fine = _finetunes(graph)
    for mode in ("scratch", "sqs"):
        fractions = {}
        for label, node in fine.items():
            if label.startswith(f"{mode}-"):
                fractions[node.params["label_fraction"]] = node
                assert node.params["mode"] == mode
                assert node.variant.get("pretrain") == (None if mode == "scratch" else "full")
        assert sorted(fractions) == [0.1, 0.25, 0.5, 1.0]
    assert len(fine) == 7 + 8


def test_every_finetuning_is_evaluated_and_reported_on_the_paper_resources(graph):
    fine = _finetunes(graph)
    evaluates = {n.variant["evaluate_occupancy"]: n for n in graph.nodes.values() if n.kind == "evaluate_occupancy"}
    assert set(evaluates) == set(fine)
    for label, node in evaluates.items():
        assert graph.nodes[node.inputs["finetune_occupancy"]] is fine[label]
    report = graph.nodes["report"]
    assert sum(graph.nodes[up].kind == "evaluate_occupancy" for up in report.inputs.values()) == len(fine)
    for node in list(fine.values()):
        assert node.params["batch_size"] == 8 and node.params["epochs"] == 20.0
