"""Hostile mmdet3d info pickles beside a good one: each bad file is one quarantine record, each bad entry is
quarantined with its field, and the good sample reads exactly as it did alone."""

import copy
import math
import pickle
import struct
from dataclasses import fields, is_dataclass
from pathlib import Path

import numpy as np
import pytest

from sqs.data.mmdet3d import read_samples
from sqs.data.sample import BadInput, Sample

SAMPLE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-sample"
PKL = SAMPLE_DIR / "n015-2018-07-24-11-22-45+0800.pkl"

pytestmark = pytest.mark.skipif(not PKL.exists(), reason="the real nuScenes sample is not beside the repository")


@pytest.fixture(scope="module")
def infos():
    with open(PKL, "rb") as f:  # the real file, trusted here only to build test files from it
        return pickle.load(f)


@pytest.fixture()
def folder(tmp_path, infos):
    """A data folder with the sample's files (linked) and good.pkl, the real infos rewritten by pickle.dumps."""
    for f in SAMPLE_DIR.iterdir():
        if f.suffix != ".pkl":
            (tmp_path / f.name).symlink_to(f)
    (tmp_path / "good.pkl").write_bytes(pickle.dumps(infos, protocol=2))
    return tmp_path


def same(a, b):
    if is_dataclass(a):
        assert type(a) is type(b)
        for f in fields(a):
            same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            same(x, y)
    else:
        assert a == b


def split(items):
    samples = [s for s in items if isinstance(s, Sample)]
    bad = [b for b in items if isinstance(b, BadInput)]
    assert len(samples) + len(bad) == len(items)
    return samples, bad


P2_OS_SYSTEM = b"\x80\x02cposix\nsystem\nX\x05\x00\x00\x00touch\x85R."
ONE_TIB = (b"\x80\x02cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R(K\x01(\x8a\x06"
           + (1 << 40).to_bytes(6, "little") + b"tcnumpy\ndtype\nX\x02\x00\x00\x00u1\x89\x88\x87R"
           b"(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"
           b"\x89C\x08\x00\x00\x00\x00\x00\x00\x00\x00tb.")  # _reconstruct + BUILD of a (2^40,) uint8 array


def _call(module, name, arg="1"):
    return f"\x80\x02c{module}\n{name}\nX\x01\x00\x00\x00{arg}\x85R.".encode("latin-1")


# numpy.dtype('V8') + BUILD of a state declaring an object field, then scalar(dtype, 8 bytes the file chose)
FORGED_SCALAR = (b"\x80\x02cnumpy.core.multiarray\nscalar\ncnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87R"
                 b"(K\x03X\x01\x00\x00\x00|N(X\x01\x00\x00\x00at}X\x01\x00\x00\x00acnumpy\ndtype\n"
                 b"X\x02\x00\x00\x00O8\x89\x88\x87RK\x00\x86sK\x08K\x01K\x1btbC\x08AAAAAAAA\x86R.")


def test_each_hostile_pickle_is_one_record_and_the_good_sample_is_unchanged(folder, infos):
    (alone,) = list(read_samples(folder))
    hostile = {
        "os_system.pkl": (P2_OS_SYSTEM, "refusing to unpickle posix.system"),
        "eval.pkl": (_call("builtins", "eval"), "refusing to unpickle builtins.eval"),
        "getattr.pkl": (_call("builtins", "getattr"), "refusing to unpickle builtins.getattr"),
        "forged_scalar.pkl": (FORGED_SCALAR, "dtype 'V8' refused"),
        "structured.pkl": (pickle.dumps({"data_list": [np.zeros(2, "f4,i4")]}), "dtype 'V8' refused"),
        "object_array.pkl": (pickle.dumps({"data_list": np.array([1, "a"], object)}), "dtype 'O8' refused"),
        "one_tib.pkl": (ONE_TIB, "over the limit of"),
        "truncated.pkl": (PKL.read_bytes()[:5000], "truncated"),
        "empty.pkl": (b"", "empty file"),
        "huge_string.pkl": (b"\x80\x02\x8d" + struct.pack("<Q", 1 << 40) + b"x.", "over the limit"),
        "recursive.pkl": (pickle.dumps((lambda x: (x.append(x), x)[1])([]), protocol=2), "recursive"),
        "not_infos.pkl": (pickle.dumps([1, 2]), "expected an info_version 1.1 dict"),
    }
    bad_tables = {
        "negative_category.pkl": {"car": -1, "truck": 1},
        "huge_category.pkl": {"car": 0, "truck": 10**12},
        "float_category.pkl": {"car": 0.0},
        "duplicate_category.pkl": {"car": 0, "truck": 0},
        "table_not_a_dict.pkl": ["car"],
    }
    for name, (data, _) in hostile.items():
        (folder / name).write_bytes(data)
    for name, table in bad_tables.items():
        broken = copy.deepcopy(infos)
        broken["metainfo"]["categories"] = table
        (folder / name).write_bytes(pickle.dumps(broken, protocol=2))

    samples, bad = split(list(read_samples(folder)))
    (good,) = samples
    same(good, alone)
    by_file = {b.file: b for b in bad}
    assert len(bad) == len(by_file) == len(hostile) + len(bad_tables)
    for name, (_, phrase) in hostile.items():
        assert phrase in by_file[name].reason, by_file[name]
        assert by_file[name].field == "" and by_file[name].sample == ""
        assert name in by_file[name].reason  # the reason names the file (and the offset, for refusals)
    assert "byte 2 (GLOBAL)" in by_file["os_system.pkl"].reason
    for name in bad_tables:
        assert "metainfo.categories" in by_file[name].reason, by_file[name]


def test_a_single_unreadable_pickle_ends_the_read_with_one_error(tmp_path):
    bad = tmp_path / "only.pkl"
    bad.write_bytes(P2_OS_SYSTEM)
    with pytest.raises(ValueError, match=r"only\.pkl: byte 2 \(GLOBAL\): refusing to unpickle posix\.system"):
        list(read_samples(bad))
    (tmp_path / "second.pkl").write_bytes(b"")
    with pytest.raises(ValueError, match="none of its 2 info pickles can be read"):
        list(read_samples(tmp_path))


def _broken_entries(infos):
    """(entry, the field its quarantine record must name, a phrase of the reason) for each kind of damage."""
    real = infos["data_list"][0]
    cases = []

    def case(field, phrase, edit):
        entry = copy.deepcopy(real)
        entry["token"] = f"t{len(cases)}"
        edit(entry)
        cases.append((entry, field, phrase))

    def inst(j, key, value):
        return lambda e: e["instances"][j].__setitem__(key, value)

    case("instances[2].bbox_label_3d", "class index in -1..9", inst(2, "bbox_label_3d", 10))
    case("instances[2].bbox_label_3d", "class index in -1..9", inst(2, "bbox_label_3d", -2))
    case("instances[2].bbox_label_3d", "class index", inst(2, "bbox_label_3d", 1.5))
    case("instances[3].bbox_3d", "(7,)", inst(3, "bbox_3d", [1.0, 2, 3, 4, 5, 6]))
    case("instances[3].bbox_3d", "finite", inst(3, "bbox_3d", [1.0, 2, math.nan, 4, 5, 6, 0]))
    case("instances[3].bbox_3d", "(7,)", inst(3, "bbox_3d", ["1", 2, 3, 4, 5, 6, 0]))
    case("instances[3].bbox_3d", "positive", inst(3, "bbox_3d", [1.0, 2, 3, 4, -5, 6, 0]))
    case("instances[4].velocity", "(2,)", inst(4, "velocity", [0.0, 0.0, 0.0]))
    case("instances[4].velocity", "non-infinite", inst(4, "velocity", [math.inf, 0.0]))
    case("instances[5].num_lidar_pts", "count", inst(5, "num_lidar_pts", -3))
    case("instances[5]", "expected a dict", lambda e: e["instances"].__setitem__(5, "box"))
    case("token", "non-empty string", lambda e: e.__setitem__("token", 12345))
    case("timestamp", "finite timestamp", lambda e: e.__setitem__("timestamp", "soon"))
    case("timestamp", "finite timestamp", lambda e: e.__setitem__("timestamp", math.inf))
    case("timestamp", "finite timestamp", lambda e: e.__setitem__("timestamp", 1e300))
    case("images.CAM_BACK.img_path", "non-empty string", lambda e: e["images"]["CAM_BACK"].__setitem__("img_path", 7))
    case("images.CAM_BACK.img_path", "escapes", lambda e: e["images"]["CAM_BACK"].__setitem__("img_path", "../../x"))
    case("images.CAM_FRONT.timestamp", "finite", lambda e: e["images"]["CAM_FRONT"].__setitem__("timestamp", None))
    case("images.CAM_FRONT.cam2img", "(3, 3)", lambda e: e["images"]["CAM_FRONT"].__setitem__("cam2img", [[1, 2]]))
    case("images.CAM_FRONT_LEFT", "missing", lambda e: e["images"].pop("CAM_FRONT_LEFT"))
    case("lidar_points.lidar2ego", "finite", lambda e: e["lidar_points"]["lidar2ego"][0].__setitem__(0, math.nan))
    case("lidar_points.lidar_path", "non-empty string", lambda e: e["lidar_points"].__setitem__("lidar_path", None))
    case("ego2global", "missing", lambda e: e.pop("ego2global"))
    case("instances", "expected a list", lambda e: e.__setitem__("instances", {"a": 1}))
    case("scene_token", "string", lambda e: e.__setitem__("scene_token", b"raw"))
    case("", "not a dict", lambda e: e.clear() or None)
    cases[-1] = ("not an entry", "", "not a dict")
    return cases


def test_each_broken_entry_is_quarantined_with_its_field(folder, infos):
    (alone,) = list(read_samples(folder))
    cases = _broken_entries(infos)
    ignored = copy.deepcopy(infos["data_list"][0])
    ignored["token"] = "with-ignored-box"
    ignored["instances"][0]["bbox_label_3d"] = -1  # mmdet3d's label for a category outside the classes
    broken = copy.deepcopy(infos)
    broken["data_list"] = [entry for entry, _, _ in cases] + [ignored]
    (folder / "entries.pkl").write_bytes(pickle.dumps(broken, protocol=2))

    samples, bad = split(list(read_samples(folder)))
    assert len(bad) == len(cases)
    for i, ((entry, field, phrase), record) in enumerate(zip(cases, bad)):
        assert record.file == ("../../x" if phrase == "escapes" else "entries.pkl")  # paths.py names the path
        assert record.field == (f"data_list[{i}].{field}" if field else f"data_list[{i}]"), record
        assert phrase in record.reason, record
        token = entry.get("token") if isinstance(entry, dict) else None
        assert record.sample == (token if isinstance(token, str) else f"entries.pkl#{i}")
    kept = {s.token: s for s in samples}
    assert set(kept) == {alone.token, "with-ignored-box"}
    same(kept[alone.token], alone)
    with_ignored = kept["with-ignored-box"]
    assert len(with_ignored.boxes) == len(alone.boxes) == 69  # the ignored box is kept, without a class name
    assert with_ignored.boxes.labels[0] == "" and with_ignored.boxes.labels[1:] == alone.boxes.labels[1:]
    assert alone.boxes.labels[0] == "pedestrian"


def test_a_folder_with_hostile_pickles_ingests_the_good_one(ray_session, folder, tmp_path, capsys):
    from sqs.cli import main

    (folder / "os_system.pkl").write_bytes(P2_OS_SYSTEM)
    (folder / "one_tib.pkl").write_bytes(ONE_TIB)
    out = tmp_path / "out"
    args = ["ingest", "--source", str(folder), "--format", "mmdet3d", "--out", str(out)]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "ingest: 1 samples in 1 shards" in err and "2 inputs quarantined" in err
    import pyarrow.parquet as pq

    records = pq.read_table(out / "quarantine.parquet").to_pylist()
    assert sorted(r["file"] for r in records) == ["one_tib.pkl", "os_system.pkl"]
    assert main(args + ["--strict"]) == 1
    assert "--strict: 2 inputs quarantined" in capsys.readouterr().err

    only = tmp_path / "only.pkl"
    only.write_bytes(P2_OS_SYSTEM)
    assert main(["ingest", "--source", str(only), "--format", "mmdet3d", "--out", str(tmp_path / "o2")]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "refusing to unpickle posix.system" in lines[0] and "Traceback" not in lines[0]
