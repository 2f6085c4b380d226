"""The smoke pipeline's synth and ingest stages on a three-node Ray cluster on this machine (a 0-CPU head that
only runs the driver, and two 1-CPU workers with the worker-only resource of sqs/pipeline/resources.py), read
back from the run's event log: where each stage task and each shard task ran, and what happens when the node
writing shards is killed mid-ingest.

The cluster lives in a subprocess (this file run as a script): a second Ray instance in the pytest process
would clash with the session's `ray_session`. The script is the run's driver and writes what it saw as JSON.
"""

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "pipelines" / "smoke.toml"
SMALL = ["synth.image_size=[45,80]", "ingest.image_size=[32,88]", "ingest.shard_size=1"]

pytestmark = pytest.mark.cluster


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """Run the two-node scenario once; its report (see `main`)."""
    out = tmp_path_factory.mktemp("nodes")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_ADDRESS", "SQS_WORKER_RESOURCE"))}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, __file__, str(out)], env=env, capture_output=True, text=True,
                          timeout=420)
    # A killed raylet's dying words (state dumps, log tails) would bury the traceback.
    said = "\n".join(line for line in done.stderr.splitlines() if "(raylet)" not in line and "state-dump" not in line)
    assert done.returncode == 0, done.stdout[-3000:] + said[-8000:]
    return json.loads((out / "report.json").read_text()), out


def test_stage_and_shard_tasks_run_on_both_workers_and_never_on_the_head(scenario):
    report, _ = scenario
    head, workers = report["head"], set(report["workers"])
    events = report["placement"]["events"]
    started = {e["node"]: e["ray_node"] for e in events if e["event"] == "started"}
    finished = {e["node"]: e for e in events if e["event"] == "finished"}
    assert set(started) == {"synth", "ingest"} and events[-1]["event"] == "run_finished"
    assert started["synth"] == finished["synth"]["ray_node"] == report["node_a"]  # pinned by --set
    assert started["ingest"] == finished["ingest"]["ray_node"] == report["node_b"]
    assert set(started.values()) == workers and head not in started.values()
    shards = finished["ingest"]["task_nodes"]
    # 4 one-sample shards, 2 at a time, on the workers only. Ray's SPREAD is best effort: a worker still busy
    # starting a task is passed over, and in the full suite all 4 have landed on one worker (twice in one day).
    assert set(shards) <= workers and sum(shards.values()) == 4


def test_a_zero_cpu_stage_task_is_kept_off_the_head_by_the_worker_resource(scenario):
    report, _ = scenario
    events = report["kill"]["events"]
    (ingest,) = [e for e in events if e["event"] == "started" and e["node"] == "ingest"]
    assert ingest["ray_node"] in report["workers"] and ingest["ray_node"] != report["head"]


def test_killing_the_node_writing_shards_mid_ingest_lets_the_run_finish_with_every_shard_once(scenario):
    report, out = scenario
    kill = report["kill"]
    events = kill["events"]
    assert events[-1]["event"] == "run_finished", events[-3:]
    (finished,) = [e for e in events if e["event"] == "finished" and e["node"] == "ingest"]
    assert kill["killed"] in report["workers"] and kill["killed"] != finished["ray_node"]
    assert kill["shards_before_kill"] < kill["shards"] and kill["killed_at"] < finished["finished"]
    # The survivor wrote at least what was missing when the other node died; every shard counted once. The count
    # is taken when remove_node returns, and the killed node (1 CPU: one shard task at a time) can still publish
    # the shard it was writing while it dies: one shard of slack, seen under load.
    assert sum(finished["task_nodes"].values()) == kill["shards"]
    assert finished["task_nodes"].get(finished["ray_node"], 0) >= kill["shards"] - kill["shards_before_kill"] - 1
    assert finished["task_nodes"].get(kill["killed"], 0) <= kill["shards_before_kill"] + 1
    dataset = Path(kill["output"]) / "dataset"
    names = json.loads((dataset / "manifest.json").read_text())["shards"]
    assert sorted(p.name for p in (dataset / "shards").iterdir()) == sorted(names)  # no `.tmp-` leftovers
    import pyarrow.parquet as pq

    rows = pq.read_table(dataset / "samples.parquet").to_pylist()
    assert len(rows) == len({r["token"] for r in rows}) == kill["shards"] == len(names)
    assert sorted(r["shard"] for r in rows) == sorted(names)
    assert kill["problems"] == []  # every published file matches files.sha256 (verify.deep_problems)


# -- the scenario, in its own process ---------------------------------------------------------------------------


def main(out: Path) -> None:
    import ray
    import ray._common.utils
    import ray._private.utils
    from ray.cluster_utils import Cluster

    # Cluster records its address in /tmp/ray/ray_current_cluster, where every plain `ray.init()` on this
    # machine (other users' tests included) would find and join it; keep it out of there.
    ray._private.utils.write_ray_address = lambda *args, **kwargs: None
    ray._common.utils.reset_ray_address = lambda *args, **kwargs: None
    temp = tempfile.mkdtemp(prefix="sqsn-", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    cluster = Cluster(initialize_head=True, enable_token_auth=False, head_node_args={
        "num_cpus": 0, "include_dashboard": False, "temp_dir": temp})
    try:
        a = cluster.add_node(num_cpus=1, resources={"sqs_worker": 1000, "node_a": 1})
        b = cluster.add_node(num_cpus=1, resources={"sqs_worker": 1000, "node_b": 1})
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, log_to_driver=False)
        report = {"head": cluster.head_node.node_id, "node_a": a.node_id, "node_b": b.node_id,
                  "workers": [a.node_id, b.node_id], "driver": ray.get_runtime_context().get_node_id()}
        report["placement"] = placement_run(out / "placement")
        report["kill"] = kill_run(out / "kill", cluster, {a.node_id: a, b.node_id: b})
        (out / "report.json").write_text(json.dumps(report, indent=1))
    finally:
        ray.shutdown()
        cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def placement_run(root: Path) -> dict:
    """synth pinned to node a, ingest to node b (custom resources), four one-sample shards."""
    from sqs.pipeline.executor import run_pipeline
    from sqs.pipeline.events import read_events
    from sqs.pipeline.graph import load

    sets = [*SMALL, "synth.samples_per_scene=4", "synth.resources.resources.node_a=1",
            "ingest.resources.resources.node_b=1"]
    graph = load(SMOKE, sets, root=str(root))
    result = run_pipeline(graph, only=["ingest"], stream=sys.stderr)
    return {"events": read_events(result.events)}


def kill_run(root: Path, cluster, workers: dict) -> dict:
    """Eight one-sample shards; once the first is complete, kill the worker that does not run the ingest task
    (it is writing a shard then: two shard tasks run at once, one per node)."""
    from sqs.pipeline.cache import Store
    from sqs.pipeline.events import read_events
    from sqs.pipeline.executor import run_pipeline
    from sqs.pipeline.graph import load
    from sqs.pipeline.verify import deep_problems

    shards = 8
    graph = load(SMOKE, [*SMALL, f"synth.samples_per_scene={shards}"], root=str(root))
    store = Store.from_uri(graph.root)
    node = graph.nodes["ingest"]
    work = Path(store.local_work_dir(node.stage, node.key)) / "dataset" / "shards"
    outcome = {}
    runner = threading.Thread(target=lambda: outcome.update(result=_run(run_pipeline, graph, store)))
    runner.start()
    killed, killed_at, before = None, None, 0
    deadline = time.time() + 300
    while runner.is_alive() and killed is None and time.time() < deadline:
        time.sleep(0.05)
        complete = [p for p in work.glob("shard_*.zarr") if ".tmp-" not in p.name] if work.is_dir() else []
        ingest_node = _started_on(store, outcome, "ingest")
        if complete and ingest_node:
            victim = next(n for n in workers if n != ingest_node)
            killed_at = time.time()
            cluster.remove_node(workers[victim], allow_graceful=False)
            killed = victim
            # Counted once remove_node returns: the node can publish at most the one shard in flight after.
            before = len([p for p in work.glob("shard_*.zarr") if ".tmp-" not in p.name])
            print(f"killed node {victim[:8]} with {before} of {shards} shards complete", file=sys.stderr)
    runner.join(timeout=300)
    result = outcome.get("result")
    if isinstance(result, BaseException):
        raise result
    manifest = store.manifest(node.stage, node.key)
    return {"events": read_events(result.events), "killed": killed, "killed_at": killed_at,
            "shards_before_kill": before, "shards": shards, "output": store.path(node.stage, node.key),
            "problems": deep_problems(store.fs, store.path(node.stage, node.key), manifest)}


def _run(run_pipeline, graph, store):
    try:
        return run_pipeline(graph, store, only=["ingest"], stream=sys.stderr)
    except BaseException as e:  # handed to the main thread, which raises it
        return e


def _started_on(store, outcome, stage: str) -> str:
    """The Ray node of `stage`'s task from the live event log (the root is local, so it is written as it goes)."""
    from sqs.pipeline.events import read_events

    for log in (Path(store.base) / "_runs").glob("*/events.jsonl"):
        try:
            events = read_events(log)
        except ValueError:  # a line half-written right now
            continue
        for e in events:
            if e["event"] == "started" and e.get("node") == stage:
                return e.get("ray_node", "")
    return ""


if __name__ == "__main__":
    main(Path(sys.argv[1]))
