"""The cost of a trustworthy run root on pipelines/demo.toml: fingerprinting, loading, the cache-hit check.

    python bench/runroot.py [--repeats 5] [--files-per-camera 2000]

Prints JSON lines, medians over `--repeats` runs, each beside its baseline measured in the same run:
  load_cold       a fresh `python -c` that imports sqs.pipeline.graph and loads the demo, this checkout (code
                  fingerprints included) vs the code before the change (`--baseline-commit`, checked out from git
                  into a temporary folder; it imported torch to load a pipeline)
  load_warm       a second `graph.load` in the same process (code fingerprints cached per process) vs the same
                  for the old code
  fingerprint     the fingerprints of every demo stage function from one cold CodeIndex (parse + import graph),
                  in a process that has imported torch (as `sqs run` has)
  hit_check       `executor.plan` on a root where every demo node is published (a few dummy files each; ingest a
                  shard-like folder of 200 chunk files): manifests, file lists and sizes, input builds. Baseline:
                  reading the manifests alone, which was the whole check before
  status          `status.pipeline_status` on that root
  data            `fingerprint.card_fingerprint` of a nuScenes-layout card with 6 camera folders of
                  `--files-per-camera` files and 3 table files (sampled stats), vs listing the folders alone
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "pipelines" / "demo.toml"
sys.path.insert(0, str(ROOT))

from sqs.data.card import DatasetCard  # noqa: E402
from sqs.pipeline.cache import Store  # noqa: E402
from sqs.pipeline.executor import plan  # noqa: E402
from sqs.pipeline.fingerprint import CodeIndex, card_fingerprint  # noqa: E402
from sqs.pipeline.graph import load  # noqa: E402
from sqs.pipeline.status import pipeline_status  # noqa: E402

LOAD = ("import sys, time; t = time.perf_counter(); from sqs.pipeline.graph import load; g = load({demo!r}); "
        "t1 = time.perf_counter(); load({demo!r}); t2 = time.perf_counter(); "
        "print(t1 - t, t2 - t1, 'torch' in sys.modules)")


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def load_times(roots: list[Path], repeats: int) -> list[tuple[float, float, bool]]:
    """Per package root: (cold, warm) medians of a fresh interpreter's first and second demo load, and whether
    torch came in. The roots take turns, so that a busy machine slows them alike."""
    runs = {root: [] for root in roots}
    for _ in range(repeats):
        for root in roots:
            out = subprocess.run([sys.executable, "-c", LOAD.format(demo=str(DEMO))], capture_output=True,
                                 text=True, env=dict(os.environ, PYTHONPATH=str(root)), check=True).stdout.split()
            runs[root].append((float(out[0]), float(out[1]), out[2] == "True"))
    return [(statistics.median(r[0] for r in runs[root]), statistics.median(r[1] for r in runs[root]),
             runs[root][0][2]) for root in roots]


def fake_root(graph, folder: Path) -> Store:
    """Publish a few dummy files for every node of `graph`, with the manifests a real run would write."""
    store = Store.from_uri(str(folder))
    manifests = {}
    for node in graph.nodes.values():
        out = store.begin(node.stage, node.key)
        (out / "metrics.json").write_text("{}")
        if node.kind == "ingest":
            chunks = out / "dataset" / "shards" / "shard_00000.zarr"
            chunks.mkdir(parents=True)
            for i in range(200):
                (chunks / f"c{i}").write_bytes(os.urandom(64))
        manifests[node.id] = store.publish(out, {
            "stage": node.stage, "node": node.id, "kind": node.kind, "key": node.key, "params": node.params,
            "inputs": {n: graph.nodes[up].key for n, up in node.inputs.items()},
            "input_builds": {n: manifests[up]["build"] for n, up in node.inputs.items()}, "code": node.code,
            "data": node.data, "metrics": {}, "run": "bench", "timings": {"started": 0, "finished": 0, "seconds": 0}})
    return store


def fake_dataset(folder: Path, per_camera: int) -> DatasetCard:
    (folder / "v1.0-trainval").mkdir(parents=True)
    for table in ("sample", "sample_data", "scene"):
        (folder / "v1.0-trainval" / f"{table}.json").write_bytes(os.urandom(1 << 20))
    for cam in range(6):
        cam_dir = folder / "samples" / f"CAM_{cam}"
        cam_dir.mkdir(parents=True)
        for i in range(per_camera):
            (cam_dir / f"{i:06d}.jpg").write_bytes(b"\xff\xd8")
    return DatasetCard(name="bench", format="nuscenes", root=str(folder), version="v1.0-trainval")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--files-per-camera", type=int, default=2000)
    ap.add_argument("--baseline-commit", default="d457d0a", help="the code before the change")
    args = ap.parse_args()
    emit = lambda **record: print(json.dumps(record), flush=True)  # noqa: E731

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = tmp / "old"
        old.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline_commit, "sqs"],
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
        (new_cold, new_warm, new_torch), (old_cold, old_warm, old_torch) = load_times([ROOT, old], args.repeats)
        emit(bench="load_cold", pipeline="demo", seconds=round(new_cold, 4), baseline_seconds=round(old_cold, 4),
             ratio=round(new_cold / old_cold, 3), imports_torch=new_torch, baseline_imports_torch=old_torch)
        emit(bench="load_warm", pipeline="demo", seconds=round(new_warm, 4), baseline_seconds=round(old_warm, 4),
             ratio=round(new_warm / old_warm, 3))

        graph = load(DEMO, root=str(tmp / "root"))
        fns = {node.kind: graph.stages[node.kind] for node in graph.nodes.values()}
        fp = timed(lambda: (lambda index: [index.fingerprint(fn) for fn in fns.values()])(CodeIndex()), args.repeats)
        emit(bench="fingerprint", pipeline="demo", stage_functions=len(fns), seconds=round(fp, 4))

        store = fake_root(graph, tmp / "root")
        assert all(m is not None for m in plan(graph, store).values()), "every node should be a hit"
        hit = timed(lambda: plan(graph, store), args.repeats)
        manifests_only = timed(lambda: [store.manifest(n.stage, n.key) for n in graph.nodes.values()], args.repeats)
        emit(bench="hit_check", pipeline="demo", nodes=len(graph.nodes), seconds=round(hit, 4),
             baseline_seconds=round(manifests_only, 4), ratio=round(hit / manifests_only, 2))
        status = timed(lambda: pipeline_status(graph, store), args.repeats)
        emit(bench="status", pipeline="demo", nodes=len(graph.nodes), seconds=round(status, 4))

        card = fake_dataset(tmp / "data", args.files_per_camera)
        data = timed(lambda: card_fingerprint(card), args.repeats)
        listing = timed(lambda: [os.listdir(p) for p, _, _ in os.walk(card.root)], args.repeats)
        emit(bench="data", files=6 * args.files_per_camera, table_bytes=3 << 20, seconds=round(data, 4),
             baseline_seconds=round(listing, 4), ratio=round(data / listing, 2))


if __name__ == "__main__":
    main()
