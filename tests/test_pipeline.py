"""The stage graph, the cache and the Ray executor, on toy stages; then pipelines/smoke.toml on the real ones."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.fs as pafs
import pytest
from ray import cloudpickle

from sqs.pipeline.cache import MANIFEST, Store
from sqs.pipeline.events import read_events
from sqs.pipeline.executor import StageFailed, plan, run_local, run_pipeline
from sqs.pipeline.graph import PipelineError, apply_override, load, resolve
from sqs.pipeline.outputs import Output

REPO = Path(__file__).resolve().parents[1]

# Toy stages travel to Ray workers by value: the workers cannot import this test module.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def source(ctx, p: dict) -> dict:
    (ctx.out / "value.txt").write_text(str(p["value"]))
    return {"value": p["value"], "pid": os.getpid()}


def scale(ctx, p: dict, up: Output) -> dict:
    """Reads its one input's value.txt, sleeps, writes value * factor; waits while `hold_while` exists and
    fails if `fail_if` exists (files, so that a test can change them without changing the stage's key)."""
    value = int((up.dir() / "value.txt").read_text())
    time.sleep(p.get("sleep", 0))
    while p.get("hold_while") and Path(p["hold_while"]).exists():
        time.sleep(0.1)
    if p.get("fail_if") and Path(p["fail_if"]).exists():
        raise ValueError(f"boom in {ctx.node.id}")
    (ctx.out / "value.txt").write_text(str(value * p.get("factor", 2)))
    return {"value": value * p.get("factor", 2), "pid": os.getpid()}


def total(ctx, p: dict, **inputs: Output) -> dict:
    values = {name: int((up.dir() / "value.txt").read_text()) for name, up in inputs.items()}
    (ctx.out / "value.txt").write_text(str(sum(values.values())))
    return {"value": sum(values.values()), "inputs": values}


TOY = {"source": source, "scale": scale, "total": total}


def toy_graph(**stage_overrides):
    """src -> a, src -> b, (a, b) -> join; `stage_overrides` merge into the stage tables."""
    stages = {
        "src": {"kind": "source", "value": 3},
        "a": {"kind": "scale", "inputs": ["src"], "factor": 2},
        "b": {"kind": "scale", "inputs": ["src"], "factor": 5},
        "join": {"kind": "total", "inputs": ["a", "b"]},
    }
    for name, table in stage_overrides.items():
        stages.setdefault(name, {}).update(table)
    return resolve({"name": "toy", "stages": stages}, "toy.toml", TOY)


def quiet_run(graph, store, **kw):
    return run_pipeline(graph, store, stages=TOY, stream=open(os.devnull, "w"), **kw)


# -- the graph, no Ray --------------------------------------------------------------------------------------


def test_variants_expand_into_branches_followed_paired_and_gathered():
    raw = {"stages": {
        "ingest": {"kind": "source", "value": 1},
        "pretrain": {"kind": "scale", "inputs": ["ingest"], "variants": ["full", "nodepth"]},
        "finetune": {"kind": "total", "inputs": ["ingest", "pretrain"], "variants": ["scratch", "sqs"],
                     "variant": {"scratch": {"inputs": ["ingest"], "factor": 1}}},
        "evaluate": {"kind": "scale", "inputs": ["finetune"]},
        "report": {"kind": "total", "inputs": ["evaluate[*]"]},
        "pick": {"kind": "total", "inputs": ["pretrain[full]"]},
    }}
    g = resolve(raw, "p.toml", TOY)
    assert list(g.nodes) == [
        "ingest", "pretrain[full]", "pretrain[nodepth]",
        "finetune[scratch]", "finetune[full,sqs]", "finetune[nodepth,sqs]",
        "evaluate[scratch]", "evaluate[full,sqs]", "evaluate[nodepth,sqs]", "report", "pick[full]"]
    assert g.nodes["finetune[scratch]"].inputs == {"ingest": "ingest"}  # scratch does not wait for pretraining
    assert g.nodes["finetune[scratch]"].params == {"factor": 1}
    assert g.nodes["finetune[full,sqs]"].inputs == {"ingest": "ingest", "pretrain": "pretrain[full]"}
    assert g.nodes["evaluate[nodepth,sqs]"].inputs == {"finetune": "finetune[nodepth,sqs]"}
    assert sorted(g.nodes["report"].inputs) == ["evaluate[full,sqs]", "evaluate[nodepth,sqs]", "evaluate[scratch]"]
    assert len({n.key for n in g.nodes.values()}) == len(g.nodes)  # every branch has its own output folder
    assert g.select(["finetune"]) == ["finetune[scratch]", "finetune[full,sqs]", "finetune[nodepth,sqs]"]
    assert g.descendants(["pretrain[full]"]) == {"finetune[full,sqs]", "evaluate[full,sqs]", "report", "pick[full]"}


def test_a_changed_parameter_changes_exactly_the_stage_and_its_dependants_keys():
    before = toy_graph()
    after = toy_graph(a={"factor": 3})
    changed = {n for n in before.nodes if before.nodes[n].key != after.nodes[n].key}
    assert changed == {"a", "join"}


def test_parameters_resolve_through_the_stage_dataclass_with_errors_naming_the_field():
    g = load(REPO / "pipelines" / "smoke.toml", ["ingest.shard_size=4", "synth.image_size=[45, 80]"])
    assert g.nodes["ingest"].params["shard_size"] == 4
    assert g.nodes["ingest"].params["depth_range"] == (1.0, 50.0)  # the default, part of the key
    assert g.nodes["synth"].params["image_size"] == (45, 80)
    assert g.nodes["ingest"].resources.task_options(trains=False)["num_cpus"] == 0
    with pytest.raises(PipelineError, match=r"stages\.ingest\.shard_sise: unknown field"):
        load(REPO / "pipelines" / "smoke.toml", ["ingest.shard_sise=4"])
    with pytest.raises(PipelineError, match=r"stages\.ingest\.shard_size: expected an integer"):
        load(REPO / "pipelines" / "smoke.toml", ["ingest.shard_size=many"])
    with pytest.raises(PipelineError, match="no stage 'ingets'"):
        load(REPO / "pipelines" / "smoke.toml", ["ingets.shard_size=4"])


def test_pipeline_file_errors_name_the_field():
    with pytest.raises(PipelineError, match=r"stages\.b\.inputs: unknown stage 'nope'"):
        resolve({"stages": {"b": {"kind": "scale", "inputs": ["nope"]}}}, "p.toml", TOY)
    with pytest.raises(PipelineError, match="cycle: a -> b -> a"):
        resolve({"stages": {"a": {"kind": "scale", "inputs": ["b"]}, "b": {"kind": "scale", "inputs": ["a"]}}},
                "p.toml", TOY)
    with pytest.raises(PipelineError, match=r"stages\.x\.kind: unknown stage kind 'scal'"):
        resolve({"stages": {"x": {"kind": "scal"}}}, "p.toml", TOY)
    with pytest.raises(PipelineError, match=r"stages\.x\.resources\.num_cpu: unknown field"):
        resolve({"stages": {"x": {"kind": "source", "resources": {"num_cpu": 1}}}}, "p.toml", TOY)
    with pytest.raises(PipelineError, match="expected STAGE.KEY=VALUE"):
        apply_override({"stages": {"a": {}}}, "a=1")


def test_a_training_stage_asks_no_cpu_and_gets_its_train_settings():
    g = resolve({"stages": {"pretrain": {"kind": "source", "train": {"num_workers": 2, "max_failures": 3}}}},
                "p.toml", TOY)
    node = g.nodes["pretrain"]
    options = node.resources.task_options(trains=node.train is not None)
    assert options == {"num_cpus": 0, "num_gpus": 0, "max_retries": 0}
    assert node.train.failure_config().max_failures == 3
    assert node.train.scaling_config().num_workers == 2
    assert node.key == resolve({"stages": {"pretrain": {"kind": "source", "train": {"num_workers": 8}}}},
                               "p.toml", TOY).nodes["pretrain"].key  # where it runs is not what it computes


def test_an_fsspec_root_publishes_and_reads_back(tmp_path):
    store = Store.from_uri("memory://sqs-test/root", scratch=tmp_path / "scratch")
    assert not store.is_local
    folder = store.begin("src", "k1")
    (folder / "a.txt").write_text("hello")
    (folder / "sub").mkdir()
    (folder / "sub" / "b.bin").write_bytes(b"\x00" * 10)
    manifest = store.publish(folder, {"stage": "src", "key": "k1", "timings": {"seconds": 0}})
    assert store.manifest("src", "k1")["build"] == manifest["build"]
    assert store.keys("src") == ["k1"]
    entries = {e["path"]: e for e in manifest["outputs"]}
    assert entries["a.txt"]["sha256"] == hashlib.sha256(b"hello").hexdigest()
    assert entries["sub"]["bytes"] == 10 and entries["sub"]["files"] == 1
    local = store.local_dir(manifest)
    assert (local / "a.txt").read_text() == "hello" and (local / "sub" / "b.bin").stat().st_size == 10


# -- the executor on Ray ------------------------------------------------------------------------------------


def test_stages_run_in_dependency_order_with_independent_branches_in_parallel(ray_session, tmp_path):
    g = toy_graph(a={"sleep": 3.0}, b={"sleep": 3.0})
    store = Store.from_uri(str(tmp_path / "root"))
    result = quiet_run(g, store)
    assert result.states == {n: "finished" for n in g.nodes}
    assert result.manifests["join"]["metrics"]["inputs"] == {"a": 6, "b": 15}
    events = read_events(result.events)
    done = {e["node"]: e for e in events if e["event"] == "finished"}
    assert done["src"]["finished"] <= min(done["a"]["started"], done["b"]["started"])
    assert max(done["a"]["finished"], done["b"]["finished"]) <= done["join"]["started"]
    # Both sleep 3 s; the second worker process can take a second or more to start on a busy machine.
    overlap = min(done["a"]["finished"], done["b"]["finished"]) - max(done["a"]["started"], done["b"]["started"])
    assert overlap > 0.5, f"a and b did not run side by side: {done['a']}, {done['b']}"
    assert {e["node"] for e in events if e["event"] == "started"} == set(g.nodes)
    assert (Path(result.events).parent / "logs" / "a.log").exists()

    out = tmp_path / "root" / "join" / g.nodes["join"].key
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["inputs"] == {"a": g.nodes["a"].key, "b": g.nodes["b"].key}
    assert manifest["outputs"] == [{"path": "value.txt", "bytes": 2, "files": 1,
                                    "sha256": hashlib.sha256(b"21").hexdigest()}]
    assert {"python", "ray", "pyarrow"} <= set(manifest["versions"]) and manifest["timings"]["seconds"] >= 0
    assert (out / "files.sha256").read_text() == f"{hashlib.sha256(b'21').hexdigest()}  value.txt\n"

    again = quiet_run(g, store)
    assert again.states == {n: "cached" for n in g.nodes}


def test_a_failing_stage_fails_the_run_by_name_and_the_rerun_runs_only_it_and_its_dependants(ray_session, tmp_path):
    flag = tmp_path / "fail"
    flag.touch()
    g = toy_graph(b={"fail_if": str(flag)})
    store = Store.from_uri(str(tmp_path / "root"))
    with pytest.raises(StageFailed, match=r"stage b failed: ValueError: boom in b") as failure:
        quiet_run(g, store)
    assert isinstance(failure.value.errors["b"], ValueError)
    assert "boom in b" in Path(failure.value.logs["b"]).read_text()  # the traceback is in the stage's log
    assert [n for n in g.nodes if store.manifest(g.nodes[n].stage, g.nodes[n].key)] == ["src", "a"]
    events = read_events(store.run_path(failure.value.run_id, "events.jsonl"))
    assert [e["node"] for e in events if e["event"] == "skipped"] == ["join"]

    flag.unlink()
    rerun = quiet_run(g, store)
    assert rerun.states == {"src": "cached", "a": "cached", "b": "finished", "join": "finished"}
    assert rerun.manifests["join"]["metrics"]["value"] == 21


def test_an_interrupted_run_resumes_where_it_stopped(ray_session, tmp_path):
    hold = tmp_path / "hold"
    hold.touch()
    pipeline = tmp_path / "toy.toml"
    pipeline.write_text(f"""
[stages.src]
kind = "source"
value = 3
[stages.a]
kind = "scale"
inputs = ["src"]
hold_while = "{hold}"
""")
    script = tmp_path / "sqs_toy.py"  # the `sqs` command with this module's toy stages
    script.write_text(f"import sys\nsys.path.insert(0, {str(Path(__file__).parent)!r})\n"
                      "from test_pipeline import TOY\nfrom sqs.cli import main\n"
                      "sys.exit(main(sys.argv[1:], stages=TOY))\n")
    root = tmp_path / "root"
    driver = subprocess.Popen([sys.executable, str(script), "run", str(pipeline), "--root", str(root)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    g = load(pipeline, stages=TOY, root=str(root))
    store = Store.from_uri(str(root))
    deadline = time.time() + 60
    while not list(root.glob("a/.tmp-*")) and time.time() < deadline:  # src is done and a has begun
        time.sleep(0.2)
    driver.send_signal(signal.SIGINT)  # Ctrl-C
    output = driver.communicate(timeout=60)[0]
    assert driver.returncode == 130, output
    assert "interrupted" in output
    assert store.manifest("src", g.nodes["src"].key) and not store.manifest("a", g.nodes["a"].key)
    (run_dir,) = (root / "_runs").iterdir()
    assert read_events(run_dir / "events.jsonl")[-1]["event"] == "run_interrupted"

    hold.unlink()
    assert quiet_run(g, store).states == {"src": "cached", "a": "finished"}
    assert not list(root.glob("a/.tmp-*"))  # the interrupted attempt's folder is gone


def test_force_and_a_changed_parameter_recompute_exactly_what_depends_on_them(ray_session, tmp_path):
    store = Store.from_uri(str(tmp_path / "root"))
    quiet_run(toy_graph(), store)
    changed = quiet_run(toy_graph(a={"factor": 3}), store)
    assert changed.states == {"src": "cached", "a": "finished", "b": "cached", "join": "finished"}
    assert changed.manifests["join"]["metrics"]["value"] == 24
    forced = quiet_run(toy_graph(), store, force=["a"])
    assert forced.states == {"src": "cached", "a": "finished", "b": "cached", "join": "finished"}
    assert forced.manifests["join"]["metrics"]["value"] == 21
    only = quiet_run(toy_graph(b={"factor": 7}), store, only=["b"])
    assert only.states == {"src": "cached", "b": "finished"}  # join is not wanted; a is not needed
    steps = plan(toy_graph(), store, only=["join"])
    assert list(steps) == ["join"] and steps["join"]["key"] == toy_graph().nodes["join"].key  # a hit needs nothing
    steps = plan(toy_graph(), store, force=["b"])
    assert [n for n, m in steps.items() if m is None] == ["b", "join"]


def test_uri_roots_compute_in_scratch_publish_to_the_root_and_download_inputs(ray_session, tmp_path):
    (tmp_path / "bucket").mkdir()
    subtree = pafs.SubTreeFileSystem(str(tmp_path / "bucket"), pafs.LocalFileSystem())
    store = Store(subtree, "runs/toy", uri="subtree://bucket/runs/toy", scratch=tmp_path / "scratch")
    assert not store.is_local
    g = toy_graph()
    result = quiet_run(g, store)
    assert result.manifests["join"]["metrics"]["value"] == 21
    published = tmp_path / "bucket" / "runs" / "toy" / "join" / g.nodes["join"].key
    assert (published / "value.txt").read_text() == "21" and (published / MANIFEST).exists()
    assert (tmp_path / "bucket" / "runs" / "toy" / "_runs" / result.run_id / "logs" / "join.log").exists()
    assert (tmp_path / "scratch" / "inputs" / "src" / g.nodes["src"].key / "value.txt").exists()
    assert quiet_run(g, store).states == {n: "cached" for n in g.nodes}

    file_store = Store.from_uri((tmp_path / "viafile").as_uri())  # file:// is a local root: written in place
    assert file_store.is_local
    assert quiet_run(g, file_store).manifests["join"]["metrics"]["value"] == 21
    assert (tmp_path / "viafile" / "join" / g.nodes["join"].key / "value.txt").read_text() == "21"


def test_run_local_runs_the_stage_in_this_process_on_cached_or_computed_inputs(tmp_path):
    store = Store.from_uri(str(tmp_path / "root"))
    g = toy_graph()
    manifest = run_local(g, "a", store, stages=TOY, stream=open(os.devnull, "w"))
    assert manifest["metrics"]["pid"] == os.getpid()
    assert store.manifest("src", g.nodes["src"].key)["metrics"]["pid"] == os.getpid()  # missing input: computed here
    src_build = store.manifest("src", g.nodes["src"].key)["build"]
    again = run_local(g, "a", store, stages=TOY, stream=open(os.devnull, "w"))
    assert again["build"] != manifest["build"]  # the named stage always runs...
    assert store.manifest("src", g.nodes["src"].key)["build"] == src_build  # ...on its cached input


# -- the real stages --------------------------------------------------------------------------------------


def test_smoke_pipeline_runs_end_to_end_then_is_all_cache_hits(ray_session, tmp_path):
    g = load(REPO / "pipelines" / "smoke.toml", root=str(tmp_path / "runs"))
    store = Store.from_uri(g.root)
    first = run_pipeline(g, store, stream=open(os.devnull, "w"))
    assert set(first.states) == set(g.nodes) and set(first.states.values()) == {"finished"}
    assert {"synth", "ingest", "pretrain", "export"} <= set(first.states)
    metrics = first.manifests["ingest"]["metrics"]
    assert metrics["samples"] == 2 and metrics["shards"] == 1 and metrics["quarantined"] == 0
    dataset = tmp_path / "runs" / "ingest" / g.nodes["ingest"].key / "dataset"
    assert (dataset / "samples.parquet").exists() and len(list((dataset / "shards").glob("*.zarr"))) == 1
    pretrained = first.manifests["pretrain"]
    assert pretrained["metrics"]["step"] == 4 and pretrained["metrics"]["world_size"] == 2
    outputs = {e["path"] for e in pretrained["outputs"]}
    assert {"model.pt", "config.json", "metrics.jsonl", "previews"} <= outputs
    assert not (tmp_path / "runs" / "pretrain" / f"{g.nodes['pretrain'].key}.work").exists()  # checkpoints gone
    second = run_pipeline(g, store, stream=open(os.devnull, "w"))
    assert second.states == {node: "cached" for node in g.nodes}
