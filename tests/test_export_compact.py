"""Compact exports: float16 geometry where the query interaction does not notice it, the flipped view only when a
fine-tuning flips, and the bytes per sample in the export's summary (its manifest metrics)."""

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from sqs.data.dataset import ShardDataset
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS

NET = replace(PRESETS["demo"], embed_dims=32, ffn_dims=64, num_gaussians=60, scale_range=(0.1, 1.0))
PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


@pytest.fixture(scope="module")
def exports(one_keyframe_dataset, tmp_path_factory):
    """(dataset, the model, {flip_views: (export folder, summary)}) for one random 'pre-trained' model."""
    from sqs.infer.export import export
    from sqs.infer.export_config import ExportConfig

    root = tmp_path_factory.mktemp("export-compact")
    torch.manual_seed(3)
    model = SQSPretrainer(NET).eval()
    (root / "pre").mkdir()
    torch.save(model.state_dict(), root / "pre" / "model.pt")
    (root / "pre" / "config.json").write_text(json.dumps({"pretrain": {"model": asdict(NET)}}))
    out = {}
    for flips in (True, False):
        folder = root / f"export-{flips}"
        out[flips] = folder, export(root / "pre", one_keyframe_dataset, folder,
                                    ExportConfig(alpha_thresh=0.0, flip_views=flips, workers=1))  # fmt: skip
    return one_keyframe_dataset, model, out


def test_geometry_is_float16_except_the_means_and_round_trips(exports):
    from sqs.model.exported_queries import ExportedQueries

    data, model, out = exports
    folder, _ = out[True]
    row = ShardDataset(data).rows[0]
    group = zarr.open_group(str(folder / "queries" / row["shard"]), mode="r")
    dtypes = {name: str(group[name].dtype) for name in ("means", "scales", "quats", "opacities", "colors", "feats")}
    assert dtypes == {"means": "float32", "scales": "float16", "quats": "float16", "opacities": "float16",
                      "colors": "float16", "feats": "float16"}  # fmt: skip
    item = ShardDataset(data)[0]
    with torch.no_grad():
        ref = model(item["images"][None], item["intrinsics"][None].float(), item["cam2lidar"][None].float())
    got = ExportedQueries(folder).sample(row["shard"], row["row"], False, row["token"])
    g = ref.gaussians
    np.testing.assert_allclose(got["means"], g.means[0].numpy(), atol=1e-4)  # float32: the export's own rounding
    for name, want in (("scales", g.scales), ("quats", g.quats), ("opacities", g.opacities)):
        # float16 keeps 11 significant bits: a relative error of at most 2^-11 (plus the export's batch rounding)
        np.testing.assert_allclose(got[name], want[0].numpy(), rtol=2 ** -11, atol=1e-5, err_msg=name)
    assert not np.array_equal(got["opacities"], g.opacities[0].numpy())  # it is float16: not bit-equal


def test_without_the_flipped_view_the_export_halves_and_mirrors_view_zero(exports):
    from sqs.model.exported_queries import ExportedQueries, mirror_y

    data, _, out = exports
    (both, with_flip), (plain, without) = out[True], out[False]
    assert (with_flip["views"], without["views"]) == (2, 1)
    row = ShardDataset(data).rows[0]
    assert zarr.open_group(str(plain / "queries" / row["shard"]), mode="r")["feats"].shape[1] == 1
    for summary, folder in ((with_flip, both), (without, plain)):
        on_disk = sum(f.stat().st_size for f in (folder / "queries").rglob("*") if f.is_file())
        assert summary["bytes"] == on_disk and summary["bytes_per_sample"] == round(on_disk / summary["samples"])
    chunks = [sum(f.stat().st_size for f in (folder / "queries").rglob("c/**/*") if f.is_file())
              for folder in (both, plain)]  # the samples' data, without the stores' metadata
    assert 0 < chunks[1] < 0.6 * chunks[0] and without["bytes_per_sample"] < with_flip["bytes_per_sample"]
    reader = ExportedQueries(plain)
    flipped, view0 = (reader.sample(row["shard"], row["row"], f) for f in (True, False))
    means, quats = mirror_y(view0["means"], view0["quats"])
    np.testing.assert_array_equal(flipped["means"], means)
    np.testing.assert_array_equal(flipped["quats"], quats)
    np.testing.assert_array_equal(flipped["feats"], view0["feats"])


def test_float16_geometry_moves_the_interaction_less_than_float16_features():
    """At the paper's density (a 28 x 28 x 8 m corner 20-48 m out, where float16 steps are coarsest, with 2,007
    Gaussians): the stated tolerance is the float16 features' own effect (at most 1e-3 on outputs of RMS 1, no
    neighbour change); scales, quaternions and opacities stay inside it, float16 means do not (so they stay
    float32)."""
    from sqs.infer.export_precision import interaction_error

    box = (20.0, 20.0, -5.0, 48.0, 48.0, 3.0)
    count = round(25_600 * (28 * 28 * 8) / (100 * 100 * 8))
    feats = interaction_error(("feats",), count, box, queries=512)
    assert 0 < feats["max_abs"] < 1e-3 and feats["neighbours_changed"] == 0
    geometry = interaction_error(("scales", "quats", "opacities"), count, box, queries=512)
    assert geometry["neighbours_changed"] == 0 and 0 < geometry["max_abs"] <= 1e-3
    means = interaction_error(("means",), count, box, queries=512)
    assert means["neighbours_changed"] > 0.01 and means["max_abs"] > 10 * feats["max_abs"]


def test_the_pipeline_decides_the_flipped_view_from_the_fine_tunings_that_read_the_queries():
    from sqs.pipeline.graph import load

    def flip_views(*overrides):
        graph = load(PIPELINES / "smoke.toml", overrides)
        return graph.nodes["export"].params["flip_views"], graph.nodes["export"].key

    both_flip, key = flip_views()  # the sqs occupancy branch flips (demo preset: 0.5)
    assert both_flip is True
    none, key_none = flip_views("finetune_occupancy.flip_prob=0.0")  # the tiny detection preset flips neither
    assert none is False and key_none != key  # the choice is in the export's key
    assert flip_views("finetune_occupancy.flip_prob=0.0", "finetune_detection.flip_prob=0.5")[0] is True
    assert flip_views("finetune_occupancy.flip_prob=0.0", "export.flip_views=true")[0] is True  # set: kept
