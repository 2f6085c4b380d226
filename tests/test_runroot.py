"""A run root that can be trusted: code and data in the keys, verified outputs, one writer per key, build lineage,
resumable ingest, SIGTERM, typed stage inputs checked at load, `sqs graph`."""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.fs as pafs
import pytest
from ray import cloudpickle

from sqs.cli import main
from sqs.data.shard import read_shard, write_shard
from sqs.pipeline.cache import Store
from sqs.pipeline.events import read_events
from sqs.pipeline.executor import plan, run_local, run_pipeline
from sqs.pipeline.fingerprint import CodeIndex
from sqs.pipeline.graph import PipelineError, load, resolve
from sqs.pipeline.lock import FileLock
from sqs.pipeline.outputs import Output
from sqs.pipeline.stages import STAGES
from sqs.pipeline.status import pipeline_status

REPO = Path(__file__).resolve().parents[1]
PIPELINES = sorted((REPO / "pipelines").glob("*.toml"))
cloudpickle.register_pickle_by_value(sys.modules[__name__])


# -- toy stages: what they import is what their fingerprint hashes ------------------------------------------


def uses_geometry(ctx, p: dict) -> dict:
    from sqs.data import geometry  # noqa: F401  (the import is the point: it puts geometry.py in the key)

    (ctx.out / "value.txt").write_text("1")
    return {}


def uses_card(ctx, p: dict) -> dict:
    from sqs.data.card import load_card  # noqa: F401

    (ctx.out / "value.txt").write_text("2")
    return {}


def pinned(ctx, p: dict) -> dict:
    from sqs.data import geometry  # noqa: F401

    (ctx.out / "value.txt").write_text("3")
    return {}


pinned.code_version = "1"


def follows(ctx, p: dict, up: Output) -> dict:
    (ctx.out / "value.txt").write_text((up.dir() / "value.txt").read_text() + "+")
    return {}


def chunks(ctx, p: dict) -> dict:
    """A folder of small files, like a zarr store; `counter` (a file) counts the computations."""
    (ctx.out / "store").mkdir()
    for i in range(3):
        (ctx.out / "store" / str(i)).write_bytes(bytes([i]) * (10 + i))
    if p.get("counter"):
        with open(p["counter"], "a") as f:
            f.write("x")
    return {}


def hold(ctx, p: dict, up: Output | None = None) -> dict:
    while Path(p["hold_while"]).exists():
        time.sleep(0.1)
    (ctx.out / "value.txt").write_text("held")
    return {}


TOY = {"uses_geometry": uses_geometry, "uses_card": uses_card, "pinned": pinned, "follows": follows,
       "chunks": chunks, "hold": hold}


def quiet():
    return open(os.devnull, "w")


def copy_package(tmp_path) -> Path:
    dest = tmp_path / "pkg" / "sqs"
    shutil.copytree(REPO / "sqs", dest, ignore=lambda folder, names: [
        n for n in names if n == "__pycache__" or (not n.endswith(".py") and not (Path(folder) / n).is_dir())])
    return dest


# -- 1. code in the key ---------------------------------------------------------------------------------------


def test_editing_a_module_makes_exactly_the_stages_that_import_it_stale_with_the_reason(tmp_path):
    package = copy_package(tmp_path)
    raw = {"name": "code", "stages": {
        "geo": {"kind": "uses_geometry"}, "card": {"kind": "uses_card"}, "pin": {"kind": "pinned"},
        "after": {"kind": "follows", "inputs": ["geo"]}}}
    g = resolve(raw, "code.toml", TOY, code=CodeIndex(package))
    store = Store.from_uri(str(tmp_path / "root"))
    for target in ("after", "card", "pin"):
        run_local(g, target, store, stream=quiet())
    assert {r["node"]: r["state"] for r in pipeline_status(g, store)[1]} == {
        "geo": "cached", "card": "cached", "pin": "done", "after": "cached"}  # done: computed by the latest run

    with open(package / "data" / "geometry.py", "a") as f:
        f.write("\n# an edit\n")
    edited = resolve(raw, "code.toml", TOY, code=CodeIndex(package))
    changed = {n for n in g.nodes if g.nodes[n].key != edited.nodes[n].key}
    assert changed == {"geo", "after"}  # card.py is untouched; `pin` pins its fingerprint with code_version
    rows = {r["node"]: r for r in pipeline_status(edited, store)[1]}
    assert (rows["geo"]["state"], rows["geo"]["reasons"]) == ("stale", ["code"])
    assert (rows["after"]["state"], rows["after"]["reasons"]) == ("stale", ["input"])
    assert (rows["card"]["state"], rows["pin"]["state"]) == ("cached", "done")
    assert "stale (code)" in _status_text(edited, store)


def test_the_real_stages_fingerprint_what_they_import(tmp_path):
    package = copy_package(tmp_path)
    before = {kind: CodeIndex(package).fingerprint(fn) for kind, fn in STAGES.items()}
    with open(package / "model" / "decoder.py", "a") as f:
        f.write("\n# a model edit\n")
    after = {kind: CodeIndex(package).fingerprint(fn) for kind, fn in STAGES.items()}
    changed = {k for k in STAGES if before[k] != after[k]}
    # The data stages and the report do not import the model; everything that builds one does.
    assert changed == {"pretrain", "export", "finetune_occupancy", "evaluate_occupancy", "finetune_detection",
                       "evaluate_detection"}
    assert CodeIndex().fingerprint(STAGES["synth"]) == before["synth"]  # a byte-equal copy: the same fingerprint


# -- 2. data in the key -------------------------------------------------------------------------------------


def test_a_changed_dataset_file_makes_ingest_and_its_dependants_stale(tmp_path):
    data = tmp_path / "data"
    (data / "v1.0-mini").mkdir(parents=True)
    (data / "samples" / "CAM_FRONT").mkdir(parents=True)
    (data / "v1.0-mini" / "sample.json").write_text('[{"token": "a"}]')
    (data / "samples" / "CAM_FRONT" / "a.jpg").write_bytes(b"\xff\xd8" + b"\x00" * 100)
    (tmp_path / "card.toml").write_text(f'name = "tiny"\nformat = "nuscenes"\nroot = "{data}"\n')
    raw = {"name": "data", "dataset": "card.toml", "stages": {
        "ingest": {"kind": "uses_card"}, "after": {"kind": "follows", "inputs": ["ingest"]}}}
    where = str(tmp_path / "data.toml")
    store = Store.from_uri(str(tmp_path / "root"))
    run_local(resolve(raw, where, TOY), "after", store, stream=quiet())
    assert [r["state"] for r in pipeline_status(resolve(raw, where, TOY), store)[1]] == ["done", "done"]

    (data / "samples" / "CAM_FRONT" / "a.jpg").write_bytes(b"\xff\xd8" + b"\x00" * 200)  # re-downloaded, bigger
    rows = {r["node"]: r for r in pipeline_status(resolve(raw, where, TOY), store)[1]}
    assert (rows["ingest"]["state"], rows["ingest"]["reasons"]) == ("stale", ["data"])
    assert rows["after"]["state"] == "stale" and "input" in rows["after"]["reasons"]

    run_local(resolve(raw, where, TOY), "after", store, stream=quiet())
    (data / "v1.0-mini" / "sample.json").write_text('[{"token": "b"}]')  # same size: the table's content counts
    rows = {r["node"]: r for r in pipeline_status(resolve(raw, where, TOY), store)[1]}
    assert rows["ingest"]["reasons"] == ["data"]


# -- 3. verification ----------------------------------------------------------------------------------------


def chunk_pipeline(tmp_path, counter="") -> Path:
    path = tmp_path / "chunks.toml"
    path.write_text(f'name = "chunks"\nroot = "{tmp_path / "root"}"\n[stages.store]\nkind = "chunks"\n'
                    f'counter = "{counter}"\n[stages.after]\nkind = "follows"\ninputs = ["store"]\n'
                    f'[stages.after.resources]\nnum_cpus = 0.5\n')
    return path


def test_a_deleted_or_altered_chunk_is_reported_by_verify_and_recomputed_by_run(ray_session, tmp_path, capsys):
    counter = tmp_path / "computed"
    pipeline = chunk_pipeline(tmp_path, counter)
    (tmp_path / "after").mkdir()
    TOY_WITH_VALUE = dict(TOY, follows=_follows_store)
    assert main(["run", str(pipeline)], stages=TOY_WITH_VALUE) == 0
    assert main(["verify", str(pipeline), "--deep"], stages=TOY_WITH_VALUE) == 0
    g = load(pipeline, stages=TOY_WITH_VALUE)
    out = tmp_path / "root" / "store" / g.nodes["store"].key

    (out / "store" / "1").unlink()  # a chunk deleted by hand
    capsys.readouterr()
    assert main(["verify", str(pipeline)], stages=TOY_WITH_VALUE) == 1
    assert f"store: {out}/store/1: missing" in capsys.readouterr().out  # the stage, the file
    rows = {r["node"]: r for r in pipeline_status(g, Store.from_uri(g.root))[1]}
    assert rows["store"]["state"] == "corrupt"
    assert rows["store"]["problems"] == ["store: 2 files, the manifest lists 3", "store/1: missing"]
    assert main(["run", str(pipeline)], stages=TOY_WITH_VALUE) == 0
    assert counter.read_text() == "xx"  # recomputed, not served
    assert main(["verify", str(pipeline), "--deep"], stages=TOY_WITH_VALUE) == 0

    (out / "store" / "2").write_bytes(b"\x07" * 12)  # altered in place, same size: only the checksums see it
    capsys.readouterr()
    assert main(["verify", str(pipeline)], stages=TOY_WITH_VALUE) == 0
    assert main(["verify", str(pipeline), "--deep"], stages=TOY_WITH_VALUE) == 1
    assert f"{out}/store/2: checksum differs from files.sha256" in capsys.readouterr().out


def _follows_store(ctx, p: dict, up: Output) -> dict:
    (ctx.out / "sizes.txt").write_text(" ".join(str(f.stat().st_size) for f in sorted((up.dir() / "store").iterdir())))
    return {}


def test_a_damaged_shard_chunk_fails_to_read_instead_of_reading_as_zeros(tmp_path):
    images = np.arange(2 * 1 * 4 * 6 * 3, dtype=np.uint8).reshape(2, 1, 4, 6, 3)
    write_shard(tmp_path / "s.zarr", {"images": images, "depth": np.ones((2, 1, 4, 6), np.float16),
                                      "intrinsics": np.zeros((2, 1, 3, 3)), "cam2lidar": np.zeros((2, 1, 4, 4))}, {})
    assert (read_shard(tmp_path / "s.zarr")[0]["images"] == images).all()
    chunk = tmp_path / "s.zarr" / "images" / "c" / "1" / "0" / "0" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum"):
        read_shard(tmp_path / "s.zarr")


def test_a_download_from_an_object_store_root_is_checked_before_use(tmp_path):
    (tmp_path / "bucket").mkdir()
    store = Store(pafs.SubTreeFileSystem(str(tmp_path / "bucket"), pafs.LocalFileSystem()), "runs",
                  uri="subtree://bucket/runs", scratch=tmp_path / "scratch")
    folder = store.begin("src", "k1")
    (folder / "a.bin").write_bytes(b"\x01" * 50)
    manifest = store.publish(folder, {"stage": "src", "key": "k1", "node": "src", "timings": {"seconds": 0}})
    shutil.rmtree(tmp_path / "scratch" / "inputs")  # the publishing machine's copy: not this one's
    (tmp_path / "bucket" / "runs" / "src" / "k1" / "a.bin").write_bytes(b"\x02" * 50)  # rotted in the bucket
    with pytest.raises(RuntimeError, match="a.bin: checksum differs"):
        store.local_dir(manifest)
    assert not (tmp_path / "scratch" / "inputs" / "src" / "k1").exists()  # nothing half-trusted is kept


# -- 4. one writer per key ----------------------------------------------------------------------------------


def test_a_lock_is_exclusive_names_its_holder_and_is_taken_over_when_its_heartbeat_stops(tmp_path):
    first = FileLock.at(tmp_path / "k.lock", run_id="run-a", timeout_s=0.8)
    second = FileLock.at(tmp_path / "k.lock", run_id="run-b", timeout_s=0.8)
    assert first.try_acquire() is None
    time.sleep(0.5)
    holder = second.try_acquire()
    assert holder["run"] == "run-a" and holder["pid"] == os.getpid()
    time.sleep(0.6)  # the heartbeat (every 0.2 s) keeps it fresh past its timeout
    assert second.try_acquire()["run"] == "run-a"
    first._stop.set()  # the holder dies: no more heartbeats
    first._thread.join()
    time.sleep(1.0)
    assert second.try_acquire() is None  # taken over
    with pytest.raises(RuntimeError, match="taken over by run run-b"):
        first.check()
    second.release()
    assert not (tmp_path / "k.lock").exists()


def test_an_object_store_lock_is_written_then_read_back(tmp_path):
    fs = pafs.PyFileSystem(pafs.FSSpecHandler(__import__("fsspec").filesystem("memory")))
    a, b = FileLock(fs, "/locks/k.lock", "run-a", 30), FileLock(fs, "/locks/k.lock", "run-b", 30)
    assert a.try_acquire() is None
    assert b.try_acquire()["run"] == "run-a"
    a.release()
    assert b.try_acquire() is None
    b.release()


def test_two_runs_of_the_smoke_pipeline_on_one_root_each_finish_and_compute_every_stage_once(tmp_path):
    root = tmp_path / "root"
    cmd = [sys.executable, "-m", "sqs.cli", "run", str(REPO / "pipelines" / "smoke.toml"), "--root", str(root)]
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_TRAIN_HEALTH_CHECK_INTERVAL_S="0.2",
               RAY_TRAIN_ENABLE_PREEMPTION_WATCHER="0")
    runs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
            for _ in range(2)]
    outputs = [r.communicate(timeout=900)[0] for r in runs]
    assert [r.returncode for r in runs] == [0, 0], outputs
    events = [e for log in (root / "_runs").glob("*/events.jsonl") for e in read_events(log)]
    g = load(REPO / "pipelines" / "smoke.toml", root=str(root))
    computed = {n: sum(e["event"] == "finished" and e["node"] == n for e in events) for n in g.nodes}
    assert computed == {n: 1 for n in g.nodes}
    assert any(e["event"] == "waiting" for e in events)  # the second run waited on the first's locks
    assert any(e["event"] == "progress" and e["node"] == "pretrain" and e["total"] for e in events)
    ray_lines = [line for out in outputs for line in out.splitlines() if "(raylet)" in line or "pid=" in line]
    assert not ray_lines, ray_lines  # Ray's own lines go to _runs/<run>/logs/ray.log
    waited = next(e for e in events if e["event"] == "waiting")
    assert waited["holder_run"] != waited["run"] and "pid" in waited["holder"]
    assert main(["verify", str(REPO / "pipelines" / "smoke.toml"), "--root", str(root), "--deep"]) == 0
    assert not list(root.glob("*/*.lock")) and not list(root.glob("*/.tmp-*"))


# -- 5. lineage by build ------------------------------------------------------------------------------------


def test_a_rebuilt_input_makes_its_dependants_stale_under_equal_keys(tmp_path):
    raw = {"name": "lineage", "stages": {"src": {"kind": "chunks"}, "after": {"kind": "follows", "inputs": ["src"]}}}
    g = resolve(raw, "lineage.toml", dict(TOY, follows=_follows_store))
    store = Store.from_uri(str(tmp_path / "root"))
    first = run_local(g, "after", store, stream=quiet())
    assert first["input_builds"] == {"src": store.manifest("src", g.nodes["src"].key)["build"]}
    assert all(m is not None for m in plan(g, store).values())
    run_local(g, "src", store, stream=quiet())  # recomputed under the same key (as --force does)
    assert [n for n, m in plan(g, store).items() if m is None] == ["after"]
    rows = {r["node"]: r for r in pipeline_status(g, store)[1]}
    assert rows["src"]["state"] == "done" and (rows["after"]["state"], rows["after"]["reasons"]) == ("stale", ["input"])


# -- 6. resume inside the pipeline --------------------------------------------------------------------------


def test_a_killed_run_resumes_ingest_computing_only_the_missing_shards(ray_session, tmp_path):
    root = tmp_path / "root"
    sets = ["--set", "synth.samples_per_scene=3", "--set", "ingest.shard_size=1", "--set", "ingest.workers=1"]
    smoke = str(REPO / "pipelines" / "smoke.toml")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    driver = subprocess.Popen([sys.executable, "-m", "sqs.cli", "run", smoke, "--root", str(root), "--only", "ingest",
                               *sets], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    g = load(smoke, [s for s in sets if s != "--set"], root=str(root))
    shards = root / "ingest" / f"{g.nodes['ingest'].key}.work" / "dataset" / "shards"
    deadline = time.time() + 300
    while not list(shards.glob("shard_*.zarr/zarr.json")) and time.time() < deadline and driver.poll() is None:
        time.sleep(0.1)
    for pid in _process_tree(driver.pid):  # the driver, its local Ray and the stage's worker, mid-ingest
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    output = driver.communicate(timeout=60)[0]
    _settle(shards)
    done_before = [p for p in shards.glob("shard_*.zarr") if (p / "zarr.json").exists() and ".tmp-" not in p.name]
    assert 1 <= len(done_before) < 3, output
    assert not (root / "ingest" / g.nodes["ingest"].key / "manifest.json").exists()

    store = Store.from_uri(str(root))
    result = run_pipeline(g, store, only=["ingest"], stream=quiet(), lock_timeout_s=2)  # the dead run's lock
    metrics = result.manifests["ingest"]["metrics"]
    assert result.states["ingest"] == "finished"
    assert metrics["shards"] == 3 and metrics["skipped_shards"] == len(done_before) and metrics["samples"] == 3
    assert main(["verify", smoke, "--root", str(root), *sets, "--deep"]) == 0
    assert not shards.parent.parent.exists()  # the work folder is gone once published


def _process_tree(root: int) -> list[int]:
    """`root` and every process descended from it (Ray's workers set their own process groups)."""
    children = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            pid, rest = stat.read_text().split(" (", 1)
        except OSError:
            continue
        children.setdefault(int(rest.rsplit(") ", 1)[1].split()[1]), []).append(int(pid))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def _settle(folder: Path, quiet_s: float = 3.0) -> None:
    """Wait until the folder's listing has not changed for `quiet_s` seconds."""
    last, since = None, time.time()
    while time.time() - since < quiet_s:
        now = sorted(p.name for p in folder.iterdir())
        if now != last:
            last, since = now, time.time()
        time.sleep(0.2)


# -- 7. SIGTERM ---------------------------------------------------------------------------------------------


def test_sigterm_cancels_logs_run_interrupted_uploads_the_log_and_exits_143(tmp_path):
    flag = tmp_path / "hold"
    flag.touch()
    pipeline = tmp_path / "hold.toml"
    pipeline.write_text(f'name = "hold"\n[stages.a]\nkind = "hold"\nhold_while = "{flag}"\n')
    script = tmp_path / "sqs_toy.py"
    script.write_text(f"import sys\nsys.path.insert(0, {str(Path(__file__).parent)!r})\n"
                      "from test_runroot import TOY\nfrom sqs.cli import main\n"
                      "sys.exit(main(sys.argv[1:], stages=TOY))\n")
    root = tmp_path / "root"
    driver = subprocess.Popen([sys.executable, str(script), "run", str(pipeline), "--root", str(root)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    deadline = time.time() + 120
    while not list(root.glob("a/.tmp-*")) and time.time() < deadline:
        time.sleep(0.2)
    driver.send_signal(signal.SIGTERM)
    output = driver.communicate(timeout=60)[0]
    assert driver.returncode == 143, output
    assert "terminated" in output
    (run_dir,) = (root / "_runs").iterdir()
    last = read_events(run_dir / "events.jsonl")[-1]
    assert last["event"] == "run_interrupted" and last["pending"] == ["a"]


# -- 8. typed stage inputs ----------------------------------------------------------------------------------


def test_a_pipeline_file_with_a_missing_or_extra_input_fails_at_load_naming_the_file_and_stage(tmp_path):
    extra = tmp_path / "extra.toml"
    extra.write_text('dataset = "%s"\n[stages.synth]\n[stages.synth2]\nkind = "synth"\n'
                     '[stages.ingest]\ninputs = ["synth", "synth2"]\n' % (REPO / "datasets" / "synthetic.toml"))
    with pytest.raises(PipelineError, match=rf"{extra}: stages\.ingest\.inputs: extra input 'synth2' \(synth\)"):
        load(extra)
    missing = tmp_path / "missing.toml"
    missing.write_text('[stages.synth]\n[stages.ingest]\ninputs = ["synth"]\n'
                       '[stages.pretrain]\ninputs = ["ingest"]\n[stages.export]\ninputs = ["ingest"]\n')
    with pytest.raises(PipelineError, match=rf"{missing}: stages\.export\.inputs: missing input pretrain: Pretrained"):
        load(missing)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[stages.synth]\n[stages.pretrain]\ninputs = ["synth"]\n')
    with pytest.raises(PipelineError, match=rf"{wrong}: stages\.pretrain\.inputs: extra input 'synth' \(synth\)"):
        load(wrong)
    assert main(["status", str(missing)]) == 2  # bad usage, before anything runs


def test_loading_a_pipeline_and_its_status_do_not_import_torch(tmp_path):
    pipeline = tmp_path / "data.toml"
    text = (REPO / "pipelines" / "smoke.toml").read_text()
    pipeline.write_text(text[:text.index("[stages.pretrain]")].replace(
        "../datasets/synthetic.toml", str(REPO / "datasets" / "synthetic.toml")))
    code = (f"import sys\nfrom sqs.pipeline.graph import load\nfrom sqs.pipeline.cache import Store\n"
            f"from sqs.pipeline.status import pipeline_status\n"
            f"g = load({str(pipeline)!r}, root={str(tmp_path / 'root')!r})\n"
            f"rows = pipeline_status(g, Store.from_uri(g.root))[1]\n"
            f"assert [r['state'] for r in rows] == ['missing', 'missing'], rows\n"
            f"assert 'torch' not in sys.modules, 'torch imported'\n"
            f"from sqs.cli import main\nassert main(['status', {str(pipeline)!r}]) == 0\n"
            f"assert 'torch' not in sys.modules, 'torch imported by sqs status'\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert done.returncode == 0, done.stderr


# -- 9. sqs graph -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", PIPELINES, ids=lambda p: p.stem)
def test_sqs_graph_prints_every_pipeline_in_both_formats(path, tmp_path, capsys):
    g = load(path)
    for fmt in ("mermaid", "dot"):
        assert main(["graph", str(path), "--root", str(tmp_path / "root"), "--format", fmt]) == 0
        text = capsys.readouterr().out
        assert all(node in text for node in g.nodes) and text.count("missing") >= len(g.nodes)
        edges = sum(len(n.inputs) for n in g.nodes.values())
        assert text.count("-->" if fmt == "mermaid" else "->") == edges


def test_sqs_graph_shows_each_nodes_state(tmp_path, capsys):
    pipeline = chunk_pipeline(tmp_path)
    stages = dict(TOY, follows=_follows_store)
    g = load(pipeline, stages=stages)
    run_local(g, "store", Store.from_uri(g.root), stream=quiet())
    assert main(["graph", str(pipeline)], stages=stages) == 0
    text = capsys.readouterr().out
    assert 'n0["store<br/>done"]' in text and 'n1["after<br/>missing"]' in text and "n0 --> n1" in text


def _status_text(graph, store) -> str:
    from sqs.pipeline.status import format_status

    return format_status(pipeline_status(graph, store)[1])


def test_standalone_ingest_on_one_output_waits_for_the_writer_holding_it(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sqs = [sys.executable, "-m", "sqs.cli"]
    subprocess.run([*sqs, "synth", "--out", str(tmp_path / "src"), "--scenes", "1", "--samples-per-scene", "1",
                    "--image-size", "90x160"], check=True, capture_output=True, env=env)
    out = tmp_path / "out"
    out.mkdir()
    holder = FileLock.at(out / ".lock", run_id="another-ingest", timeout_s=60)
    assert holder.try_acquire() is None
    second = subprocess.Popen([*sqs, "ingest", "--source", str(tmp_path / "src"), "--format", "nuscenes", "--out",
                               str(out), "--image-size", "64x176", "--workers", "1"], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    reader = threading.Thread(target=lambda: [lines.append(line) for line in second.stdout], daemon=True)
    reader.start()
    deadline = time.time() + 120
    while not any("waiting" in line for line in lines) and time.time() < deadline and second.poll() is None:
        time.sleep(0.1)
    assert any("is being written by run another-ingest" in line for line in lines), lines
    time.sleep(1)
    assert second.poll() is None and not (out / "samples.parquet").exists()  # it waits, writing nothing
    holder.release()
    assert second.wait(timeout=300) == 0, lines
    reader.join(timeout=10)
    assert (out / "samples.parquet").exists()
    assert not (out / ".lock").exists()
