"""The pre-training evaluation (sqs/infer/evaluate_pretrain.py): floors, geometry and gates of a frozen network on
a 3-scene synthetic dataset (two train scenes, one held out), and their table in the report."""

import dataclasses
import json

import pytest
import torch

from sqs.infer.evaluate_pretrain import GATES, evaluate_pretrain, evenly
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS
from sqs.train.reconstruction_loss_config import LossConfig

MODEL = dataclasses.replace(PRESETS["demo"], num_gaussians=200, embed_dims=32, ffn_dims=64,
                            pc_range=(-25.0, -25.0, -3.0, 25.0, 25.0, 5.0), image_size=(64, 176))  # fmt: skip
LOSS = LossConfig(render_size=(16, 44))


@pytest.fixture(scope="module")
def three_scenes(ray_session, tmp_path_factory):
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("three-scenes")
    write_dataset(root / "nuscenes", scenes=3, samples_per_scene=1, image_size=(90, 160))
    ingest(root / "nuscenes", "nuscenes", root / "dataset", image_size=(64, 176), progress=False,
           occupancy_root=root / "nuscenes" / "surroundocc" / "samples")  # fmt: skip
    return root / "dataset"


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A pretrain output folder (model.pt, config.json) holding a network at its seeded initialisation."""
    folder = tmp_path_factory.mktemp("pretrained")
    torch.manual_seed(1)
    torch.save(SQSPretrainer(MODEL).state_dict(), folder / "model.pt")
    config = {"pretrain": {"model": dataclasses.asdict(MODEL), "input_size": [64, 176]}}
    (folder / "config.json").write_text(json.dumps(config))
    return folder


def test_evenly_spreads_positions_and_keeps_the_first():
    assert evenly(3, 16) == [0, 1, 2]
    assert evenly(10, 4) == [0, 3, 6, 9]


def test_floors_geometry_and_gates_of_a_frozen_network(three_scenes, pretrained):
    ev = evaluate_pretrain(pretrained, three_scenes, LOSS, seed=0)
    val, train = ev["val"], ev["train"]
    assert (val["samples"], train["samples"]) == (1, 2)
    # With one held-out sample the network's mean render over the split is its render.
    assert val["mean_render"]["l1"] == pytest.approx(val["network"]["l1"])
    # On the samples it was fitted to, the per-pixel median beats any constant (L1-optimal pixel by pixel).
    assert train["per_pixel_median"]["l1"] <= train["constant_depth"]["l1"] + 1e-6
    assert 0 < train["constant_depth"]["value_m"] < 50
    assert 0 < val["network"]["alpha_median"] <= 1 and val["network"]["shown_depth_ratio"] > 0
    geo = ev["geometry"]
    assert geo["position_spread_m"] is None  # one held-out sample: no spread to measure
    for value in [*geo["surface_share"].values(), *geo["train_surface_share"].values()]:
        assert 0.0 <= value <= 1.0
    for value in geo["probe_auc"].values():
        assert value is None or 0.0 <= value <= 1.0
    assert set(ev["gates"]) == set(GATES)
    depth = ev["gates"]["depth"]
    floor = min(val["per_pixel_median"]["l1"], val["mean_render"]["l1"])
    assert depth["value"] == pytest.approx(val["network"]["l1"] / floor)
    assert depth["passed"] is (depth["value"] <= 0.75)
    auc = geo["probe_auc"]
    assert ev["gates"]["probe"]["value"] == pytest.approx(auc["pretrained"] - max(auc["position"], auc["untrained"]))
    json.dumps(ev, allow_nan=False)  # JSON-ready: no NaN anywhere


def test_the_report_shows_the_learnt_vs_floor_table(three_scenes, pretrained):
    from sqs.eval.report import learnt_vs_floor

    ev = evaluate_pretrain(pretrained, three_scenes, LOSS, seed=0, max_samples=1)
    blocks = learnt_vs_floor("pretrain", ev)
    tables = [b for b in blocks if b[0] == "table"]
    assert tables[0][2][0][0] == "pre-trained network" and len(tables[0][2]) == 5
    assert any(row[0].startswith("gate depth") for row in tables[1][2])
