"""What a crash, a full disk, a hand edit or a hostile dataset leaves for the run root and ingest (issue 32): broken
lock files are taken over once older than the timeout, special and oversized files are refused before they are
read, damaged metadata is reported by file and recomputed, a huge quaternion is the rotation it says."""

import errno
import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from sqs.cli import main
from sqs.data import foxglove as fg
from sqs.data import mcap_reader, nuscenes
from sqs.data.geometry import quat_to_matrix, unit_quaternion
from sqs.pipeline.cache import Store
from sqs.pipeline.executor import plan, run_local, run_pipeline
from sqs.pipeline.graph import load
from sqs.pipeline.lock import FileLock, describe
from sqs.pipeline.outputs import Output, Pretrained
from nuscenes_tables import keyframe_files

# -- toy stages ---------------------------------------------------------------------------------------------------


def src(ctx, p: dict) -> dict:
    """A top-level file and a folder (as a zarr store); `counter` counts the computations."""
    (ctx.out / "value.txt").write_text("value")
    (ctx.out / "store").mkdir()
    for i in range(3):
        (ctx.out / "store" / str(i)).write_bytes(bytes([i]) * (10 + i))
    with open(p["counter"], "a") as f:
        f.write("x")
    return {}


def after(ctx, p: dict, up: Output) -> dict:
    (ctx.out / "copy.txt").write_text((up.dir() / "value.txt").read_text())
    return {}


TOY = {"src": src, "after": after}


def _pipeline(tmp_path) -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(f'name = "faults"\nroot = "{tmp_path / "root"}"\n[stages.src]\nkind = "src"\n'
                    f'counter = "{tmp_path / "computed"}"\n[stages.after]\nkind = "after"\ninputs = ["src"]\n')
    return path


# -- 1. locks that block for ever ---------------------------------------------------------------------------------

TIMEOUT_S = 0.6

BROKEN_LOCKS = {
    "zero-byte": b"",
    "half-written": b'{"run": "run-a", "host": "h", "pid": 1, "tok',
    "future heartbeat": json.dumps({"run": "run-a", "token": "t", "heartbeat": time.time() + 3600}).encode(),
    "heartbeat not a number": json.dumps({"run": "run-a", "token": "t", "heartbeat": "soon"}).encode(),
    "NaN heartbeat": b'{"run": "run-a", "token": "t", "heartbeat": NaN}',
    "not an object": b"[1, 2, 3]",
}


def _take_within(lock: FileLock, seconds: float) -> float:
    """Poll `lock` until it is taken; the seconds it took (fails after `seconds`, so a hang is a failure)."""
    start = time.time()
    while lock.try_acquire() is not None:
        assert time.time() - start < seconds, f"{lock.path} not taken over in {seconds} s: {lock.holder()}"
        time.sleep(0.05)
    return time.time() - start


@pytest.mark.parametrize("content", BROKEN_LOCKS.values(), ids=BROKEN_LOCKS.keys())
def test_a_broken_lock_file_is_taken_over_once_older_than_the_timeout(tmp_path, content):
    path = tmp_path / "k.lock"
    path.write_bytes(content)
    lock = FileLock.at(path, run_id="run-b", timeout_s=TIMEOUT_S)
    holder = lock.try_acquire()  # just written: it could be a taker between create and write, so it waits
    assert holder is not None
    took = _take_within(lock, 5 * TIMEOUT_S)
    assert TIMEOUT_S * 0.5 < took
    assert describe(holder).startswith("an unreadable lock (")  # what the waiting run said of it
    assert json.loads(path.read_text())["run"] == "run-b"
    lock.release()
    assert not path.exists()


def test_a_lock_dated_far_ahead_by_its_mtime_is_taken_over_at_once(tmp_path):
    path = tmp_path / "k.lock"
    path.write_bytes(b"")
    os.utime(path, (time.time() + 3600, time.time() + 3600))  # a wrong clock: waiting for it is waiting an hour
    lock = FileLock.at(path, run_id="run-b", timeout_s=TIMEOUT_S)
    assert lock.try_acquire() is None
    lock.release()


def test_a_live_lock_is_not_taken_over_and_a_lock_that_cannot_be_read_is_named(tmp_path):
    live = FileLock.at(tmp_path / "k.lock", run_id="run-a", timeout_s=TIMEOUT_S)
    assert live.try_acquire() is None
    other = FileLock.at(tmp_path / "k.lock", run_id="run-b", timeout_s=TIMEOUT_S)
    time.sleep(3 * TIMEOUT_S)  # the heartbeat keeps it fresh
    assert other.try_acquire()["run"] == "run-a"
    live.release()
    (tmp_path / "d.lock").mkdir()  # a folder in its place: no wait cures that
    with pytest.raises(OSError, match=f"{tmp_path / 'd.lock'}: cannot read the lock"):
        FileLock.at(tmp_path / "d.lock", timeout_s=TIMEOUT_S).try_acquire()


def test_a_lock_that_cannot_be_written_leaves_no_empty_file_behind(tmp_path, monkeypatch):
    def disk_full(fd, mode):
        os.close(fd)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("sqs.pipeline.lock.os.fdopen", disk_full)
    lock = FileLock.at(tmp_path / "k.lock", timeout_s=TIMEOUT_S)
    with pytest.raises(OSError, match=f"{tmp_path / 'k.lock'}: cannot write the lock"):
        lock.try_acquire()
    assert not (tmp_path / "k.lock").exists()


def test_a_zero_byte_ingest_lock_from_a_full_disk_does_not_hang_the_rerun(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_bytes(b"")
    old = time.time() - 121  # older than standalone ingest's lock timeout (120 s)
    os.utime(out / ".lock", (old, old))
    calls = []
    monkeypatch.setattr("sqs.data.ingest.ingest", lambda *a, **kw: calls.append(a))
    monkeypatch.setattr("sqs.cli.dataset.init_ray", lambda: None)
    result = []
    rerun = threading.Thread(target=lambda: result.append(main(
        ["ingest", "--source", str(tmp_path / "src"), "--format", "nuscenes", "--out", str(out)])), daemon=True)
    rerun.start()
    rerun.join(timeout=20)
    assert not rerun.is_alive(), "sqs ingest waits for ever on a zero-byte DIR/.lock"
    assert result == [0] and len(calls) == 1
    assert not (out / ".lock").exists()


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "-inf", "soon"])
def test_a_lock_timeout_that_is_not_a_finite_positive_number_is_refused(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exit_:
        main(["run", str(tmp_path / "p.toml"), f"--lock-timeout={value}"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.endswith(f"argument --lock-timeout: expected a finite number of seconds > 0, got {value!r}")
    number = float(value) if value != "soon" else value
    with pytest.raises(ValueError, match=f"{tmp_path / 'k.lock'}: lock timeout: expected a finite number"):
        FileLock.at(tmp_path / "k.lock", timeout_s=number)


def test_run_pipeline_refuses_a_zero_lock_timeout_before_anything_runs(tmp_path):
    g = load(_pipeline(tmp_path), stages=TOY)
    with pytest.raises(ValueError, match="lock_timeout_s: expected a finite number of seconds > 0, got 0"):
        run_pipeline(g, lock_timeout_s=0)
    assert not (tmp_path / "root" / "_runs").exists()


# -- 2. reads with a bound ---------------------------------------------------------------------------------------

TEN_GB = 10 << 30


def _within(seconds: float, fn):
    """`fn()` in a thread: its value, or its exception raised here; fails when it takes longer than `seconds`, so a
    read that blocks for ever is a failure, not a hung test."""
    out = {}

    def call():
        try:
            out["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test thread
            out["error"] = e

    thread = threading.Thread(target=call, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still reading after {seconds} s"
    if "error" in out:
        raise out["error"]
    return out["value"]


def _specials(folder: Path, name: str) -> dict[str, Path]:
    """A FIFO, a symlink to /dev/zero, a 10 GB sparse file and a folder, each named `<kind>-<name>`."""
    folder.mkdir(parents=True, exist_ok=True)
    os.mkfifo(folder / f"fifo-{name}")
    (folder / f"zero-{name}").symlink_to("/dev/zero")
    with open(folder / f"sparse-{name}", "wb") as f:
        f.truncate(TEN_GB)
    (folder / f"folder-{name}").mkdir()
    return {kind: folder / f"{kind}-{name}" for kind in ("fifo", "zero", "sparse", "folder")}


REFUSED = {"fifo": "is a FIFO, not a regular file", "zero": "is a character device, not a regular file",
           "folder": "is a folder, not a regular file"}


def test_images_sweeps_tables_pickles_and_occupancy_that_are_special_files_are_refused_within_seconds(tmp_path):
    from sqs.data import safe_pickle
    from sqs.data.files import MAX_IMAGE_BYTES, read_image
    from sqs.data.lidar import load_sweep
    from sqs.data.surroundocc import load_occupancy

    files = _specials(tmp_path, "x")
    readers = {"camera image": read_image, "LiDAR sweep": load_sweep, "occupancy file": load_occupancy,
               "pickle": safe_pickle.load, "table": lambda p: nuscenes._read_json(p)}
    for what, read in readers.items():
        for kind, path in files.items():
            with pytest.raises(ValueError) as refused:
                _within(5, lambda: read(path))
            said = str(refused.value)
            if kind == "sparse":
                assert f"{TEN_GB} bytes, over the" in said or "larger than" in said, (what, said)
            else:
                assert f"{what} {REFUSED[kind]}" in said, (what, kind, said)
    with pytest.raises(ValueError, match=f"^camera image is {TEN_GB} bytes, over the {MAX_IMAGE_BYTES}-byte limit$"):
        read_image(files["sparse"])
    with pytest.raises(FileNotFoundError):  # still itself: ingest says "file not found"
        read_image(tmp_path / "absent.jpg")


def test_a_fifo_or_dev_zero_table_in_a_card_root_neither_hangs_the_fingerprint_nor_reading_the_tables(tmp_path):
    from sqs.data.card import DatasetCard
    from sqs.data.synthetic import write_dataset
    from sqs.pipeline.fingerprint import card_fingerprint

    write_dataset(tmp_path / "d", scenes=1, samples_per_scene=1, image_size=(18, 32))
    card = DatasetCard(name="d", format="nuscenes", root=str(tmp_path / "d"))
    before = card_fingerprint(card)
    os.mkfifo(tmp_path / "d" / "notes.json")
    (tmp_path / "d" / "v1.0-mini" / "zero.json").symlink_to("/dev/zero")
    assert _within(10, lambda: card_fingerprint(card)) != before  # seen, not read
    table = tmp_path / "d" / "v1.0-mini" / "sample_annotation.json"
    table.unlink()
    os.mkfifo(table)
    with pytest.raises(ValueError, match=f"^{table}: table is a FIFO, not a regular file$"):
        _within(10, lambda: list(nuscenes.read_samples(tmp_path / "d", "v1.0-mini")))
    splits = tmp_path / "d" / "v1.0-mini" / "splits.json"
    splits.unlink()
    splits.symlink_to("/dev/zero")  # not taken for "no splits file", nor read until memory runs out
    with pytest.raises(ValueError, match=f"^{splits}: table is a character device"):
        nuscenes.read_splits(splits)


def test_a_special_mcap_recording_is_quarantined_and_the_others_read(tmp_path):
    os.mkfifo(tmp_path / "stuck.mcap")
    (tmp_path / "zero.mcap").symlink_to("/dev/zero")
    read = _within(10, lambda: list(mcap_reader.read_samples(tmp_path, tmp_path / "cache")))
    assert [(b.file, b.field) for b in read] == [(str(tmp_path / "stuck.mcap"), "mcap"),
                                                 (str(tmp_path / "zero.mcap"), "mcap")]
    assert read[0].reason == "MCAP recording is a FIFO, not a regular file; recording skipped"
    assert read[1].reason == "MCAP recording is a character device, not a regular file; recording skipped"


def test_ingest_quarantines_special_and_sparse_camera_and_lidar_files_and_lands_the_rest(ray_session, tmp_path):
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path / "d"
    write_dataset(root, scenes=1, samples_per_scene=5, image_size=(36, 64))
    samples = keyframe_files(root)
    swaps = {0: ("CAM_FRONT", "zero", "camera image is a character device"),
             1: ("CAM_BACK", "fifo", "camera image is a FIFO"),
             2: ("LIDAR_TOP", "fifo", "LiDAR sweep is a FIFO"),
             3: ("CAM_FRONT_LEFT", "sparse", f"camera image is {TEN_GB} bytes, over the")}
    expected = {}
    for i, (channel, kind, reason) in swaps.items():
        token, rows = samples[i]
        path = root / rows[channel]["filename"]
        path.unlink()
        made = _specials(tmp_path / "specials", str(i))[kind]
        path.symlink_to(made)
        expected[token] = (str(path), reason)
    summary = _within(300, lambda: ingest(root, "nuscenes", tmp_path / "out", image_size=(32, 48), progress=False))
    quarantine = {q["sample"]: q for q in summary.quarantine}
    for token, (file, reason) in expected.items():
        assert quarantine[token]["file"] == file and reason in quarantine[token]["reason"], quarantine[token]
    assert summary.samples == 1


# -- 3. ingest deletes only what it wrote ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def four_samples(tmp_path_factory):
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("four") / "d"
    write_dataset(root, scenes=1, samples_per_scene=4, image_size=(36, 64))
    return root


def _foreign(out: Path) -> dict[Path, bytes]:
    """A user's files among an ingest output's: a frames/ folder, a shard-like store, a temporary-like name."""
    files = {out / "frames" / "notes.txt": b"mine", out / "shards" / "shard_notes.zarr" / "zarr.json": b"{}",
             out / "shards" / "shard_notes.zarr.tmp-keep" / "x": b"x", out / "README.txt": b"readme"}
    for path, data in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return files


def test_ingest_removes_only_the_shards_its_manifest_or_work_list_names(ray_session, four_samples, tmp_path):
    from sqs.data.ingest import WORK_LIST, ingest

    out = tmp_path / "out"
    ingest(four_samples, "nuscenes", out, image_size=(32, 48), shard_size=2, progress=False)
    first = json.loads((out / "manifest.json").read_text())["shards"]
    mine = _foreign(out)
    # what a killed ingest left: a shard and its writer's temporary, both named in its work list
    (out / "shards" / "shard_00009_dead.zarr").mkdir()
    (out / "shards" / "shard_00009_dead.zarr.tmp-0123abcd").mkdir()
    (out / WORK_LIST).write_text(json.dumps({"shards": ["shard_00009_dead.zarr"], "frame_stores": []}))

    summary = ingest(four_samples, "nuscenes", out, image_size=(32, 48), shard_size=4, progress=False)
    assert summary.shards == 1 and summary.samples == 4
    now = json.loads((out / "manifest.json").read_text())["shards"]
    assert all(path.read_bytes() == data for path, data in mine.items())  # every file of the user's is there
    shards = sorted(p.name for p in (out / "shards").iterdir())
    assert shards == sorted([*now, "shard_notes.zarr", "shard_notes.zarr.tmp-keep"])
    assert not set(first) & set(shards)  # the earlier ingest's own shards are gone, not orphaned
    assert not (out / WORK_LIST).exists()


def test_ingest_refuses_a_non_empty_out_of_the_users_unless_overwrite(ray_session, four_samples, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("a")
    (out / "photos").mkdir()
    argv = ["ingest", "--source", str(four_samples), "--format", "nuscenes", "--out", str(out), "--image-size",
            "32x48"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"sqs ingest: {out}: holds a.txt, photos and is not an ingest output (no manifest.json or "
                   ".ingest-writing.json of one); ingest writes into an empty folder or its own output: name "
                   "another --out, or pass --overwrite to write beside these files (ingest replaces only files "
                   "of its own names)")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "photos"]  # nothing written, nothing removed

    assert main([*argv, "--overwrite"]) == 0
    assert (out / "a.txt").read_text() == "a" and (out / "photos").is_dir()
    assert json.loads((out / "manifest.json").read_text())["summary"]["samples"] == 4
    assert main(argv) == 0  # now an ingest output: a rerun needs no --overwrite


def test_a_manifest_or_work_list_naming_paths_outside_its_folders_is_refused(tmp_path):
    from sqs.data.ingest import ForeignOutput, claim_output

    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"stage": "ingest", "shards": ["../../home"], "frame_stores": []}))
    with pytest.raises(ForeignOutput, match=r"manifest.json: 'shards' is not a list of folder names"):
        claim_output(out)
    (out / "manifest.json").write_text(json.dumps({"stage": "pretrain"}))
    with pytest.raises(ForeignOutput, match=r"manifest.json: not the manifest of an ingest"):
        claim_output(out)
    assert claim_output(out, overwrite=True).shards == set()


# -- 4. damaged metadata ------------------------------------------------------------------------------------------


@pytest.fixture
def published(tmp_path):
    """(pipeline file, graph, the src output folder) with src computed once."""
    pipeline = _pipeline(tmp_path)
    g = load(pipeline, stages=TOY)
    run_local(g, "src", Store.from_uri(g.root), stream=open(os.devnull, "w"))
    return pipeline, g, tmp_path / "root" / "src" / g.nodes["src"].key


DAMAGED_MANIFESTS = {
    "empty": b"",
    "half-written": b'{"stage": "src", "key": "0123", "outp',
    "not an object": b'["src"]',
    "an object without the fields": b'{"stage": "src"}',
}


@pytest.mark.parametrize("content", DAMAGED_MANIFESTS.values(), ids=DAMAGED_MANIFESTS.keys())
def test_an_unreadable_manifest_is_reported_as_corrupt_and_recomputed(published, capsys, content):
    pipeline, g, out = published
    (out / "manifest.json").write_bytes(content)
    capsys.readouterr()
    assert main(["status", str(pipeline)], stages=TOY) == 0
    status = capsys.readouterr().out
    line = next(s for s in status.splitlines() if s.startswith("src "))
    assert "corrupt" in line and f"manifest unreadable: {out}/manifest.json (" in line
    assert main(["verify", str(pipeline)], stages=TOY) == 1
    assert f"src: corrupt (manifest unreadable: {out}/manifest.json (" in capsys.readouterr().out
    store = Store.from_uri(g.root)
    assert plan(g, store)["src"] is None  # what `sqs run` does: recompute it
    run_local(g, "after", store, stream=open(os.devnull, "w"))
    assert (out.parent.parent.parent / "computed").read_text() == "xx"
    assert main(["verify", str(pipeline), "--deep"], stages=TOY) == 0


def test_a_torn_last_event_line_is_skipped_and_a_broken_one_before_it_is_named(published, capsys):
    pipeline, g, out = published
    log = next((out.parent.parent / "_runs").glob("faults-*/events.jsonl"))
    whole = log.read_text()
    log.write_text(whole + '{"t": 1700000000.5, "run": "faults-x", "ev')  # the driver killed mid-write
    capsys.readouterr()
    assert main(["status", str(pipeline)], stages=TOY) == 0
    assert next(s for s in capsys.readouterr().out.splitlines() if s.startswith("src ")).split()[1] == "done"
    assert main(["graph", str(pipeline)], stages=TOY) == 0
    assert 'src<br/>done' in capsys.readouterr().out

    lines = whole.splitlines(keepends=True)
    log.write_text(lines[0] + "{not json\n" + "".join(lines[1:]))
    assert main(["status", str(pipeline)], stages=TOY) == 1
    assert f"{log} line 2: not an event" in capsys.readouterr().err


def test_a_broken_line_in_files_sha256_is_reported_by_file_and_line(published, capsys):
    pipeline, g, out = published
    lines = (out / "files.sha256").read_text().splitlines(keepends=True)
    (out / "files.sha256").write_text(lines[0] + "no checksum here\n" + "".join(lines[1:]))
    capsys.readouterr()
    assert main(["verify", str(pipeline), "--deep"], stages=TOY) == 1
    said = capsys.readouterr().out
    assert f"src: {out}/files.sha256 line 2: expected '<sha256>  <path>', got 'no checksum here'" in said


def _rewrite_line(out: Path, rel: str) -> None:
    """Set the files.sha256 line of `rel` to the file's current checksum, as someone covering an edit would."""
    import hashlib

    digest = hashlib.sha256((out / rel).read_bytes()).hexdigest()
    text = (out / "files.sha256").read_text()
    lines = [f"{digest}  {rel}" if line.endswith(f"  {rel}") else line for line in text.splitlines()]
    (out / "files.sha256").write_text("\n".join(lines) + "\n")


def test_an_altered_file_with_its_checksum_line_rewritten_fails_deep_verify_against_the_manifest(published, capsys):
    pipeline, g, out = published
    (out / "value.txt").write_text("VALUE")  # same size: only checksums see it
    _rewrite_line(out, "value.txt")
    (out / "store" / "1").write_bytes(b"\x07" * 11)
    _rewrite_line(out, "store/1")
    capsys.readouterr()
    assert main(["verify", str(pipeline)], stages=TOY) == 0  # sizes and file lists still agree
    assert main(["verify", str(pipeline), "--deep"], stages=TOY) == 1
    said = capsys.readouterr().out
    assert f"src: {out}/value.txt: checksum in files.sha256 differs from the manifest's" in said
    assert f"src: {out}/store: its files' lines in files.sha256 differ from the manifest's checksum" in said


# -- 5. damaged inputs do not flow on ------------------------------------------------------------------------------


def fake_pretrain(ctx, p: dict) -> dict:
    (ctx.out / "model.pt").write_bytes(bytes(range(256)) * 4)
    (ctx.out / "previews").mkdir()
    (ctx.out / "previews" / "0.png").write_bytes(b"png")
    return {}


def fake_export(ctx, p: dict, pretrain: Pretrained) -> dict:
    (ctx.out / "backbone.pt").write_bytes((pretrain.dir() / "model.pt").read_bytes()[:100])
    return {}


def test_a_stage_refuses_weights_with_a_flipped_byte_and_publishes_nothing(tmp_path, capsys):
    path = tmp_path / "weights.toml"
    path.write_text(f'name = "weights"\nroot = "{tmp_path / "root"}"\n[stages.pretrain]\nkind = "pretrain"\n'
                    '[stages.export]\nkind = "export"\ninputs = ["pretrain"]\n')
    stages = {"pretrain": fake_pretrain, "export": fake_export}
    g = load(path, stages=stages)
    store = Store.from_uri(g.root)
    run_local(g, "export", store, stream=open(os.devnull, "w"))
    weights = tmp_path / "root" / "pretrain" / g.nodes["pretrain"].key / "model.pt"
    data = bytearray(weights.read_bytes())
    data[500] ^= 0x01  # same size: the cache hit's check passes it
    weights.write_bytes(bytes(data))
    (tmp_path / "root" / "export" / g.nodes["export"].key / "manifest.json").unlink()  # export must run again

    capsys.readouterr()
    assert main(["stage", "export", "-p", str(path)], stages=stages) == 1
    err = capsys.readouterr().err
    said = f"input pretrain ({weights.parent}): model.pt: checksum differs from files.sha256; recompute it (sqs run"
    assert f"stage export failed: CorruptOutput: {said} ... --force pretrain)" in err, err
    assert store.manifest("export", g.nodes["export"].key) is None  # nothing published from damaged weights
    weights.write_bytes(bytes(data[:500]) + bytes([data[500] ^ 0x01]) + bytes(data[501:]))
    run_local(g, "export", store, stream=open(os.devnull, "w"))  # the same weights again: it runs


# -- 6. values that pass the checks but cannot run --------------------------------------------------------------

REPO = Path(__file__).resolve().parent.parent


def _refused(argv, capsys, stages=None) -> str:
    """The one line `sqs` prints when it refuses `argv` as bad usage (exit 2)."""
    capsys.readouterr()
    assert main(argv, stages=stages) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err[:2000]
    return err


@pytest.mark.parametrize("setting, said", [
    ("ingest.image_codec=bogus", "stages.ingest.image_codec: expected one of 'jpeg', 'lossless', got 'bogus'"),
    ("ingest.jpeg_quality=1000", "stages.ingest.jpeg_quality: 1000 is out of range (expected a finite number >= 1 "
                                 "and <= 100)"),
    ("ingest.image_size=[100000,100000]", "stages.ingest.image_size: (100000, 100000) is out of range"),
    ("evaluate_occupancy.device=bogus", "evaluate_occupancy.device: expected '' (CUDA when available, else CPU), "
                                        "'cpu', 'cuda' or 'cuda:N', got 'bogus'"),
])
def test_a_value_the_code_cannot_run_is_refused_at_load_in_one_line(tmp_path, capsys, setting, said):
    err = _refused(["status", str(REPO / "pipelines" / "demo.toml"), "--root", str(tmp_path), "--set", setting],
                   capsys)
    assert said in err


def test_a_stage_on_cuda_1_still_loads(tmp_path, capsys):
    assert main(["status", str(REPO / "pipelines" / "demo.toml"), "--root", str(tmp_path), "--set",
                 "evaluate_occupancy.device=cuda:1"]) == 0


def test_an_ingest_image_size_no_image_can_fill_is_refused_before_anything_runs(tmp_path, capsys):
    err = _refused(["ingest", "--source", str(tmp_path), "--format", "nuscenes", "--out", str(tmp_path / "out"),
                    "--image-size", "100000x100000"], capsys)
    assert err.startswith("sqs ingest: --image-size 100000x100000: each side of the image size (100000, 100000) "
                          "must be 1..16384 pixels")
    assert not (tmp_path / "out").exists()


def test_a_pipeline_file_that_cannot_be_read_is_named_in_one_line(tmp_path, capsys):
    cases = {"latin1.toml": "name = \"caf\xe9\"\n".encode("latin-1"),
             "nested.toml": b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n"}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    assert _refused(["status", str(tmp_path / "latin1.toml")], capsys) == (
        f"sqs status: {tmp_path / 'latin1.toml'}: not UTF-8 text (byte 11: b'\\xe9')")
    assert _refused(["status", str(tmp_path / "nested.toml")], capsys) == (
        f"sqs status: {tmp_path / 'nested.toml'}: arrays or tables nested too deeply")
    (tmp_path / "folder.toml").mkdir()
    assert _refused(["status", str(tmp_path / "folder.toml")], capsys) == (
        f"sqs status: {tmp_path / 'folder.toml'}: pipeline file is a folder, not a regular file")
    os.mkfifo(tmp_path / "fifo.toml")
    assert _within(10, lambda: _refused(["status", str(tmp_path / "fifo.toml")], capsys)) == (
        f"sqs status: {tmp_path / 'fifo.toml'}: pipeline file is a FIFO, not a regular file")


def test_a_ten_megabyte_value_gives_a_short_line(tmp_path, capsys):
    err = _refused(["status", str(REPO / "pipelines" / "smoke.toml"), "--root", str(tmp_path), "--set",
                    "ingest.image_codec=" + "x" * 10_000_000], capsys)
    assert len(err) < 1100 and "characters cut" in err and err.startswith("sqs status: ")


def test_a_duplicate_variant_label_is_refused(tmp_path, capsys):
    path = tmp_path / "twice.toml"
    path.write_text(f'root = "{tmp_path / "root"}"\n[stages.src]\nkind = "src"\ncounter = "{tmp_path / "c"}"\n'
                    'variants = ["a", "b", "a"]\n')
    assert _refused(["status", str(path)], capsys, TOY) == (
        f"sqs status: {path}: stages.src.variants: 'a' given twice")


CARD_FAULTS = {
    "syntax": ('name = "x"\nformat = "nuscenes\n', "not a TOML dataset card (Illegal character"),
    "a string for a list": ('name = "x"\nformat = "nuscenes"\ncameras = "CAM_FRONT"\n',
                            "cameras must be a non-empty list of channel names, got 'CAM_FRONT'"),
    "a camera twice": ('name = "x"\nformat = "nuscenes"\ncameras = ["CAM_FRONT", "CAM_FRONT"]\n',
                       "cameras names a channel twice"),
    "a number for a root": ('name = "x"\nformat = "nuscenes"\nroot = 3\n', "root must be a string, got 3"),
}


@pytest.mark.parametrize("text, said", CARD_FAULTS.values(), ids=CARD_FAULTS.keys())
def test_a_dataset_card_that_is_wrong_is_named_in_one_line(tmp_path, capsys, text, said):
    (tmp_path / "card.toml").write_text(text)
    path = tmp_path / "p.toml"
    path.write_text(f'dataset = "card.toml"\nroot = "{tmp_path / "root"}"\n[stages.src]\nkind = "src"\n'
                    f'counter = "{tmp_path / "c"}"\n')
    err = _refused(["status", str(path)], capsys, TOY)
    assert err.startswith(f"sqs status: {path}: dataset card: {tmp_path / 'card.toml'}: ") and said in err, err


# -- 7. errors a person can read -------------------------------------------------------------------------------


def test_an_ingest_with_no_usable_sample_fails_and_publishes_nothing(ray_session, tmp_path):
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path / "d"
    write_dataset(root, scenes=1, samples_per_scene=2, image_size=(36, 64))
    for token, rows in keyframe_files(root):
        (root / rows["CAM_FRONT"]["filename"]).unlink()
    with pytest.raises(ValueError, match=r"^ingest: no usable sample in .*: all 2 inputs quarantined \(see .*"
                                         r"quarantine.parquet\), first: .*CAM_FRONT.*file not found$"):
        ingest(root, "nuscenes", tmp_path / "out", image_size=(32, 48), progress=False)
    assert not (tmp_path / "out" / "manifest.json").exists()
    assert len(pq.read_table(tmp_path / "out" / "quarantine.parquet")) == 2  # what was wrong, to look at


def test_a_table_of_100k_nested_arrays_is_named(tmp_path):
    from sqs.data.synthetic import write_dataset

    write_dataset(tmp_path / "d", scenes=1, samples_per_scene=1, image_size=(18, 32))
    table = tmp_path / "d" / "v1.0-mini" / "sample.json"
    table.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=f"^{table}: not valid JSON: arrays or objects nested too deeply$"):
        list(nuscenes.read_samples(tmp_path / "d", "v1.0-mini"))


def test_a_failed_ray_task_is_described_in_one_line(ray_session):
    import ray

    from sqs.pipeline.executor import describe

    @ray.remote(num_cpus=0)
    def full_disk():
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(ray.exceptions.RayTaskError) as failed:
        ray.get(full_disk.remote())
    assert len(str(failed.value).splitlines()) > 3  # Ray's own message: the remote traceback
    assert describe(failed.value) == "OSError: [Errno 28] No space left on device"
    assert describe(ValueError("first\n  second\n")) == "ValueError: first (+1 lines in the log)"


@pytest.fixture
def small_disk(tmp_path):
    """A 256 KiB tmpfs (where this test may mount one: root in a container that allows it)."""
    import subprocess

    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_during_ingest_ends_in_one_line(ray_session, four_samples, small_disk, capsys):
    capsys.readouterr()
    argv = ["ingest", "--source", str(four_samples), "--format", "nuscenes", "--out", str(small_disk / "out"),
            "--image-size", "128x224", "--image-codec", "lossless", "--shard-size", "1"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err) and err[-1].startswith("sqs ingest: RuntimeError: ingest: writing shard ")
    assert err[-1].endswith("No space left on device"), err[-1]
    assert not (small_disk / "out" / ".lock").exists()  # released: the rerun after space is freed does not wait


# -- 8. numbers that overflow -------------------------------------------------------------------------------------

HALF_TURN_X = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 degrees about x: [1, 1, 0, 0] normalised


def test_a_huge_or_tiny_quaternion_is_the_rotation_it_says():
    for scale in (1e200, 1e-200, 1.0):
        q = np.array([scale, scale, 0.0, 0.0])
        np.testing.assert_allclose(unit_quaternion(q), [2**-0.5, 2**-0.5, 0, 0], atol=1e-15)
        np.testing.assert_allclose(quat_to_matrix(q), HALF_TURN_X, atol=1e-15)
    np.testing.assert_allclose(mcap_reader.slerp([1e200, 1e200, 0, 0], [1, 1, 0, 0], 0.5), [2**-0.5, 2**-0.5, 0, 0],
                               atol=1e-12)


@pytest.mark.parametrize("q", [[np.nan, 0, 0, 1], [np.inf, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0]])
def test_a_quaternion_that_is_no_rotation_is_refused_naming_the_field(q):
    with pytest.raises(ValueError, match="^ego_pose.rotation: "):
        unit_quaternion(q, "ego_pose.rotation")


def test_an_mcap_transform_with_a_huge_rotation_is_read_as_that_rotation_and_a_nan_one_names_it(tmp_path):
    rec = mcap_reader.Recording(tmp_path / "r.mcap")
    mcap_reader._add_transform(rec, fg.frame_transform(fg.MAP_FRAME, fg.EGO_FRAME, 10, [1, 2, 3], [1e200, 1e200, 0, 0]))
    np.testing.assert_allclose(rec.ego.at(10)[:3, :3], HALF_TURN_X, atol=1e-15)
    nan = fg.frame_transform(fg.MAP_FRAME, fg.EGO_FRAME, 20, [1, 2, 3], [np.nan, 0, 0, 1])
    with pytest.raises(ValueError, match=f"FrameTransform {fg.MAP_FRAME} -> {fg.EGO_FRAME} rotation: expected finite"):
        mcap_reader._add_transform(rec, nan)


def _npy_bomb(path: Path, rows: int = 10**11) -> None:
    """A .npy file whose header declares `rows` x 4 int64 (3.2 TB for 10^11), with 4 rows of data."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<i8", "fortran_order": False, "shape": (rows, 4)})
        f.write(np.zeros((4, 4), np.int64).tobytes())


def test_an_occupancy_header_declaring_1e11_rows_costs_the_labels_not_the_sample(tmp_path):
    from sqs.data.ingest import KEPT_WITHOUT_OCCUPANCY, IngestParams, convert_sample
    from sqs.data.surroundocc import NOISE, load_occupancy
    from sqs.data.synthetic import write_dataset

    _npy_bomb(tmp_path / "bomb.npy")
    with pytest.raises(ValueError, match="^the header declares 100000000000 rows, more than the grid's 640000"):
        _within(5, lambda: load_occupancy(tmp_path / "bomb.npy"))
    _npy_bomb(tmp_path / "short.npy", rows=5)
    with pytest.raises(ValueError, match=r"declares 5 rows of int64 \(160 bytes\), the file holds 128"):
        load_occupancy(tmp_path / "short.npy")

    root = tmp_path / "d"
    write_dataset(root, scenes=1, samples_per_scene=1, image_size=(18, 32))
    sample = next(iter(nuscenes.read_samples(root, "v1.0-mini", root / "surroundocc" / "samples")))
    _npy_bomb(Path(sample.occupancy_path))
    arrays, notes = _within(30, lambda: convert_sample(sample, IngestParams(image_size=(16, 32))))
    assert (arrays["occupancy"] == NOISE).all() and arrays["depth"].shape == (6, 16, 32)
    assert [(n["sample"], n["file"], n["field"], n["action"]) for n in notes] == [
        (sample.token, sample.occupancy_path, "occupancy", KEPT_WITHOUT_OCCUPANCY)]
    assert "the header declares 100000000000 rows" in notes[0]["reason"]


def test_nuscenes_rotations_scaled_by_1e200_give_the_same_poses_and_boxes(tmp_path):
    from sqs.data.synthetic import write_dataset

    write_dataset(tmp_path / "plain", scenes=1, samples_per_scene=1, image_size=(18, 32))
    shutil.copytree(tmp_path / "plain", tmp_path / "scaled")
    for name in ("ego_pose", "sample_annotation", "calibrated_sensor"):
        table = tmp_path / "scaled" / "v1.0-mini" / f"{name}.json"
        rows = json.loads(table.read_text())
        for row in rows:  # the same rotations, of norm 1e200: their squared norms overflow
            row["rotation"] = [v * 1e200 for v in row["rotation"]]
        table.write_text(json.dumps(rows))
    plain, scaled = (next(iter(nuscenes.read_samples(tmp_path / d, "v1.0-mini"))) for d in ("plain", "scaled"))
    assert np.ptp(plain.boxes.yaws) > 0.1  # boxes at several headings: the identity would not pass
    np.testing.assert_allclose(scaled.boxes.yaws, plain.boxes.yaws, atol=1e-12)
    np.testing.assert_allclose(scaled.ego2global, plain.ego2global, atol=1e-9)
    np.testing.assert_allclose(scaled.lidar2ego, plain.lidar2ego, atol=1e-12)
    for a, b in zip(plain.cameras, scaled.cameras):
        np.testing.assert_allclose(b.cam2lidar, a.cam2lidar, atol=1e-9)


# -- 9. the cluster path under its own start-up -------------------------------------------------------------------

NO_AGENT = "No available agent to submit job, please try again later."


def _submit_with_fake_ray(tmp_path, answers: list[str], retry_s: int):
    """Run cluster/submit.sh with a fake `ray` on PATH that answers `answers[i]` to its i-th call ("ok" submits,
    anything else is printed to stderr with exit 1), as Ray's job client does when the job server refuses;
    (completed process, the argument lists `ray` was called with)."""
    import subprocess
    import sys

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True)
    (tmp_path / "answers.json").write_text(json.dumps(answers))
    fake = bin_dir / "ray"
    fake.write_text(f"""#!{sys.executable}
import json, sys
calls = "{tmp_path / 'calls.jsonl'}"
with open(calls, "a") as f:
    f.write(json.dumps(sys.argv[1:]) + "\\n")
answers = json.load(open("{tmp_path / 'answers.json'}"))
answer = answers[min(sum(1 for _ in open(calls)) - 1, len(answers) - 1)]
if answer == "ok":
    print("Job submitted successfully")
    sys.exit(0)
print(f"RuntimeError: Request failed with status code 503: {{answer}}", file=sys.stderr)
sys.exit(1)
""")
    fake.chmod(0o755)
    repo = Path(__file__).resolve().parent.parent
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", RAY_AUTH_MODE="disabled",
               SQS_SUBMIT_RETRY_S=str(retry_s))
    done = subprocess.run(["bash", str(repo / "cluster" / "submit.sh"), "--no-check", "--address", "127.0.0.1:1",
                           "pipelines/smoke.toml", "--root", str(tmp_path / "runs")],
                          cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    calls = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    return done, calls


def test_submit_retries_a_head_with_no_job_agent_yet_with_one_submission_id(tmp_path):
    done, calls = _submit_with_fake_ray(tmp_path, [NO_AGENT, NO_AGENT, "ok"], retry_s=60)
    assert done.returncode == 0, done.stderr
    assert len(calls) == 3 and done.stdout.strip() == "Job submitted successfully"
    ids = {c[c.index("--submission-id") + 1] for c in calls}
    assert len(ids) == 1  # the same job each time: a retry can never submit it twice
    assert done.stderr.count("has no job agent up yet; retrying in") == 2
    assert "retrying in 1 s" in done.stderr and "retrying in 2 s" in done.stderr


def test_submit_gives_up_on_a_missing_job_agent_after_its_bound_and_never_retries_another_error(tmp_path):
    done, calls = _submit_with_fake_ray(tmp_path / "a", [NO_AGENT], retry_s=2)
    assert done.returncode == 1 and len(calls) == 2  # at 0 s and 1 s; the next try would pass the 2 s bound
    assert "still had no job agent after 2 s (SQS_SUBMIT_RETRY_S)" in done.stderr
    done, calls = _submit_with_fake_ray(tmp_path / "b", ["Job with submission_id x already exists."], retry_s=60)
    assert done.returncode == 1 and len(calls) == 1 and "retrying" not in done.stderr
