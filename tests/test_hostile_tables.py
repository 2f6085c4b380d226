"""Malformed nuScenes table rows cost their sample only; an unreadable table ends the run with one line."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from sqs.cli import main
from sqs.data import ingest as ingest_module
from sqs.data import nuscenes
from sqs.data.ingest import SKIPPED, IngestParams, ingest
from sqs.data.sample import BadInput, Sample
from sqs.data.shard import read_shard

IMAGE = (36, 64)  # synthetic camera images (H, W)
SHARD = (32, 64)  # shard images
VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("synthetic")
    write_dataset(root, scenes=2, samples_per_scene=5, seed=7, image_size=IMAGE)
    return root


def _tables(root: Path) -> dict[str, list]:
    return {p.stem: json.loads(p.read_text()) for p in (root / VERSION).glob("*.json")}


def _save(root: Path, tables: dict[str, list]) -> None:
    for name, rows in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(rows))


def _keyframe_rows(tables) -> list[tuple[dict, dict[str, dict], list[dict]]]:
    """(sample row, {channel: keyframe sample_data row}, its annotation rows) in scene, then time order."""
    channel = {c["token"]: s["channel"] for c in tables["calibrated_sensor"] for s in tables["sensor"]
               if c["sensor_token"] == s["token"]}
    data, anns = {}, {}
    for sd in tables["sample_data"]:
        if sd["is_key_frame"]:
            data.setdefault(sd["sample_token"], {})[channel[sd["calibrated_sensor_token"]]] = sd
    for a in tables["sample_annotation"]:
        anns.setdefault(a["sample_token"], []).append(a)
    samples = sorted(tables["sample"], key=lambda s: (s["scene_token"], s["timestamp"]))
    return [(s, data[s["token"]], sorted(anns.get(s["token"], []), key=lambda a: a["token"])) for s in samples]


def _ego_pose(tables, token: str) -> dict:
    return next(p for p in tables["ego_pose"] if p["token"] == token)


@pytest.fixture(scope="module")
def hostile(synthetic, tmp_path_factory):
    """The synthetic tables with one malformed row per sample for seven samples: {token: (table, field)}."""
    root = tmp_path_factory.mktemp("hostile") / "data"
    shutil.copytree(synthetic, root)
    tables = _tables(root)
    rows = _keyframe_rows(tables)
    assert len(rows) == 10 and all(len(a) >= 1 for _, _, a in rows[:7])
    expected = {}

    sample, data, anns = rows[0]
    del data["CAM_FRONT"]["filename"]
    expected[sample["token"]] = f"sample_data[{data['CAM_FRONT']['token']}].filename"

    sample, data, anns = rows[1]
    data["CAM_BACK"]["timestamp"] = str(data["CAM_BACK"]["timestamp"])
    expected[sample["token"]] = f"sample_data[{data['CAM_BACK']['token']}].timestamp"

    sample, data, anns = rows[2]
    anns[0]["size"] = anns[0]["size"][:2]
    expected[sample["token"]] = f"sample_annotation[{anns[0]['token']}].size"

    sample, data, anns = rows[3]
    pose = _ego_pose(tables, data["LIDAR_TOP"]["ego_pose_token"])
    pose["rotation"] = pose["rotation"][:3]
    expected[sample["token"]] = f"ego_pose[{pose['token']}].rotation"

    sample, data, anns = rows[4]
    anns[-1]["translation"] = [float("nan"), 0.0, 0.0]
    expected[sample["token"]] = f"sample_annotation[{anns[-1]['token']}].translation"

    sample, data, anns = rows[5]
    index = tables["sample_annotation"].index(anns[0])
    anns[0]["token"] = 12345
    expected[sample["token"]] = f"sample_annotation[#{index}].token"

    sample, data, anns = rows[6]
    sample["scene_token"] = 7
    expected[sample["token"]] = f"sample[{sample['token']}].scene_token"

    _save(root, tables)
    return root, expected, [s["token"] for s, _, _ in rows]


def test_each_malformed_row_costs_its_sample_and_names_table_and_field(hostile):
    root, expected, tokens = hostile
    items = list(nuscenes.read_samples(root, VERSION))
    bad = {b.sample: b for b in items if isinstance(b, BadInput)}
    good = [s.token for s in items if isinstance(s, Sample)]
    assert set(bad) == set(expected)
    for token, name in expected.items():
        table = name.split("[")[0]
        assert bad[token].field == name, (token, bad[token])
        assert bad[token].file == f"{VERSION}/{table}.json"
        assert bad[token].reason
    assert good == [t for t in tokens if t not in expected]  # every other sample, in order
    assert "expected 3 numbers" in bad[tokens[2]].reason and "expected 4 numbers" in bad[tokens[3]].reason
    assert "finite" in bad[tokens[4]].reason and "string token, got 12345" in bad[tokens[5]].reason
    assert "expected an integer, got '" in bad[tokens[1]].reason
    assert "expected a non-empty string, got None" in bad[tokens[0]].reason


def test_ingest_of_malformed_rows_lands_every_other_sample(ray_session, hostile, tmp_path, capsys):
    root, expected, tokens = hostile
    out = tmp_path / "out"
    summary = ingest(root, "nuscenes", out, image_size=SHARD, shard_size=2, progress=False)
    landed = [r["token"] for r in pq.read_table(out / "samples.parquet").to_pylist()]
    assert sorted(landed) == sorted(t for t in tokens if t not in expected)
    quarantine = {q["sample"]: q for q in pq.read_table(out / "quarantine.parquet").to_pylist()}
    assert set(quarantine) == set(expected)
    assert all(quarantine[t]["field"] == f and quarantine[t]["action"] == SKIPPED for t, f in expected.items())
    assert (summary.samples, summary.quarantined) == (3, 7)

    # strict: everything is still written, then the command exits 1 naming the first quarantined input
    strict = tmp_path / "strict"
    argv = ["ingest", "--source", str(root), "--format", "nuscenes", "--out", str(strict), "--image-size", "32x64",
            "--shard-size", "2", "--strict"]
    capsys.readouterr()
    assert main(argv) == 1
    assert "--strict: 7 inputs quarantined" in capsys.readouterr().err.splitlines()[-1]
    assert len(pq.read_table(strict / "samples.parquet")) == 3


@pytest.mark.parametrize("damage", ["missing", "not json", "not a list"])
def test_an_unreadable_table_ends_ingest_with_one_line_naming_it(ray_session, synthetic, tmp_path, capsys, damage):
    root = tmp_path / "data"
    shutil.copytree(synthetic, root)
    table = root / VERSION / "sample_annotation.json"
    if damage == "missing":
        table.unlink()
    else:
        table.write_text('[{"token": "a"' if damage == "not json" else '{"token": "a"}')
    capsys.readouterr()
    assert main(["ingest", "--source", str(root), "--format", "nuscenes", "--out", str(tmp_path / "out")]) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("sqs ingest: ") and str(table) in line
    assert not (tmp_path / "out" / "samples.parquet").exists()


def test_an_unexpected_error_in_one_sample_is_quarantined_by_type(synthetic, monkeypatch):
    items = list(nuscenes.read_samples(synthetic, VERSION))
    victim = items[3].token
    boxes = nuscenes._boxes

    def boxes_or_fail(db, sample, global2lidar):
        if sample == victim:
            raise KeyError("surprise")
        return boxes(db, sample, global2lidar)

    monkeypatch.setattr(nuscenes, "_boxes", boxes_or_fail)
    again = list(nuscenes.read_samples(synthetic, VERSION))
    (bad,) = [b for b in again if isinstance(b, BadInput)]
    assert (bad.sample, bad.field, bad.reason) == (victim, f"sample[{victim}]", "KeyError: 'surprise'")
    assert [s.token for s in again if isinstance(s, Sample)] == [s.token for s in items if s.token != victim]


def test_the_shard_task_quarantines_one_samples_unexpected_error_and_writes_the_others(synthetic, tmp_path,
                                                                                      monkeypatch):
    samples = list(nuscenes.read_samples(synthetic, VERSION))[:3]
    project = ingest_module.project_depths
    calls = []

    def project_or_fail(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise IndexError("index 7 is out of bounds")
        return project(*args, **kw)

    monkeypatch.setattr(ingest_module, "project_depths", project_or_fail)
    path = tmp_path / "shard.zarr"
    result = ingest_module._write_one_shard(samples, str(path), IngestParams(image_size=SHARD))
    assert result["tokens"] == [samples[0].token, samples[2].token]
    (q,) = result["quarantine"]
    assert (q["sample"], q["field"], q["reason"], q["action"]) == (
        samples[1].token, "convert_sample", "IndexError: index 7 is out of bounds", SKIPPED)
    arrays, attrs = read_shard(path)
    assert attrs["tokens"] == result["tokens"] and arrays["images"].shape[0] == 2


def test_a_reader_value_parquet_cannot_hold_is_quarantined_before_it(synthetic, monkeypatch):
    samples = list(nuscenes.read_samples(synthetic, VERSION))
    samples[1].boxes.sizes = samples[1].boxes.sizes[:, :2]
    samples[2].timestamp = "soon"
    samples[3].cameras[0].cam2lidar = np.full((4, 4), np.inf)
    monkeypatch.setattr(ingest_module.nuscenes, "read_samples", lambda *a, **kw: iter(samples + [samples[0]]))
    kept, bad = ingest_module.read_source(synthetic, "nuscenes", VERSION)
    assert [s.token for s in kept] == [samples[0].token] + [s.token for s in samples[4:]]
    assert [(b.sample, b.field) for b in bad] == [
        (samples[1].token, "boxes.sizes"), (samples[2].token, "timestamp"),
        (samples[3].token, f"{samples[3].cameras[0].channel}.cam2lidar"), (samples[0].token, "token")]
    assert "expected shape" in bad[0].reason and "16 non-finite" in bad[2].reason
    assert "duplicate sample token" in bad[3].reason
