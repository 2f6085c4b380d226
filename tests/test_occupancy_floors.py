"""Occupancy floors (sqs.eval.occupancy_floors): the frequency prior and the ground layer, on grids small enough
to score by hand, and read back from shards."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sqs.data.ingest import SAMPLES_SCHEMA
from sqs.data.shard import write_shard
from sqs.eval.occupancy_floors import LabelCounts, dataset_floors, floors

N = 255  # noise

# Grids of 1 x 2 x 3 voxels, written [column j][height k]: three training grids and one to evaluate.
TRAIN = [
    [[11, 4, 0], [14, 13, 0]],
    [[11, 0, 0], [N, 13, 15]],
    [[12, 0, 16], [14, 0, 0]],
]
VAL = [[11, 4, 0], [13, 13, N]]


def grid(columns) -> np.ndarray:
    return np.asarray([columns], dtype=np.uint8)


def counted(grids) -> LabelCounts:
    counts = LabelCounts()
    for g in grids:
        counts.add(grid(g))
    return counts


def test_the_frequency_prior_keeps_what_at_least_half_the_grids_that_label_a_voxel_hold():
    # (0, 0): 11, 11, 12 -> 11; (0, 1): a car once in three -> empty; (0, 2): vegetation once -> empty;
    # (1, 0): terrain in both grids that label it (the second is noise) -> 14; (1, 1): sidewalk twice -> 13;
    # (1, 2): manmade once -> empty.
    assert counted(TRAIN).frequency_prior().tolist() == [[[11, 0, 0], [14, 13, 0]]]
    # Half is enough: one grid of two.
    assert counted(TRAIN[:2]).frequency_prior().tolist() == [[[11, 4, 0], [14, 13, 15]]]


def test_ground_only_puts_each_columns_most_frequent_ground_voxel_and_nothing_else():
    # Column 0: (k 0, driveable) twice beats (k 0, other_flat) once; the car never counts. Column 1: (k 0, terrain)
    # and (k 1, sidewalk) are both counted twice: the lower one wins.
    assert counted(TRAIN).ground_only().tolist() == [[[11, 0, 0], [14, 0, 0]]]
    # A column with no ground in any grid stays empty, whatever else it holds.
    assert counted([[[4, 4, 0], [0, 0, 15]]]).ground_only().tolist() == [[[0, 0, 0], [0, 0, 0]]]


def test_the_floors_score_with_the_projects_metric():
    result = floors(counted(TRAIN), [grid(VAL)])
    # The val grid's noise voxel is ignored: 5 voxels count, 4 of them occupied.
    # Prior [[11, 0, 0], [14, 13, 0]]: 3 occupied, all right -> IoU 3 / 4. Classes: driveable 1/1, car 0/1,
    # sidewalk 1/2, terrain predicted but absent (1 by GaussianFormer's rule, as the 12 other absent classes).
    prior = result["frequency_prior"]
    assert prior["iou"] == pytest.approx(75.0)
    assert prior["miou"] == pytest.approx(100 * (1 + 0 + 0.5 + 13) / 16)
    assert prior["miou_present"] == pytest.approx(100 * (1 + 0 + 0.5) / 3)
    # Ground [[11, 0, 0], [14, 0, 0]]: 2 occupied, both right -> IoU 2 / 4; driveable 1, car 0, sidewalk 0.
    ground = result["ground_only"]
    assert ground["iou"] == pytest.approx(50.0)
    assert ground["miou"] == pytest.approx(100 * (1 + 0 + 0 + 13) / 16)
    assert ground["miou_present"] == pytest.approx(100 / 3)
    assert (result["train_samples"], result["samples"]) == (3, 1)


def test_bad_grids_are_named():
    counts = counted(TRAIN)
    with pytest.raises(ValueError, match=r"occupancy of tok7: shape \(2, 2, 3\)"):
        counts.add(np.zeros((2, 2, 3), np.uint8), "tok7")
    with pytest.raises(ValueError, match=r"tok8: label 17 at voxel \(0, 1, 2\)"):
        counts.add(grid([[0, 0, 0], [0, 0, 17]]), "tok8")
    with pytest.raises(ValueError, match="at least one labelled training sample"):
        LabelCounts().frequency_prior()
    with pytest.raises(ValueError, match="at least one evaluated sample"):
        floors(counts, [])


def test_dataset_floors_count_the_given_tokens_and_score_the_split(tmp_path):
    """An ingest-like folder of occupancy alone: the floors read only the tokens asked for, then the split."""
    grids = [grid(g) for g in TRAIN] + [grid(VAL), grid([[4, 4, 4], [4, 4, 4]])]
    tokens = [f"tok{i}" for i in range(len(grids))]
    splits = ["train", "train", "train", "val", "train"]
    (tmp_path / "shards").mkdir()
    rows = []
    for name, members in (("shard_a.zarr", [0, 2, 4]), ("shard_b.zarr", [1, 3])):
        write_shard(tmp_path / "shards" / name, {"occupancy": np.stack([grids[i] for i in members])}, {})
        no_boxes = {col: [] for col in SAMPLES_SCHEMA.names if col.startswith("box_")}
        rows += [{"token": tokens[i], "scene": "s", "timestamp": i, "split": splits[i], "shard": name, "row": r,
                  **no_boxes} for r, i in enumerate(members)]
    pq.write_table(pa.Table.from_pylist(rows, schema=SAMPLES_SCHEMA), tmp_path / "samples.parquet")

    # The last train sample (all car) is not among the labelled ones, so the numbers are the hand-made ones.
    assert dataset_floors(tmp_path, tokens[:3], "val") == floors(counted(TRAIN), [grid(VAL)])
    with_car = dataset_floors(tmp_path, tokens[:3] + [tokens[4]], "val")
    assert with_car["frequency_prior"]["iou"] != pytest.approx(75.0)
    with pytest.raises(KeyError, match="no sample 'tok9'"):
        dataset_floors(tmp_path, ["tok9"], "val")
