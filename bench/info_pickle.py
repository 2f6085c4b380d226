"""Reading a trainval-sized mmdet3d info pickle: `sqs.data.safe_pickle` beside the reader it replaced.

    python bench/info_pickle.py [--entries 28130] [--repeats 3]

Peak memory is about 0.4 MB per entry for either reader (~12 GB at 28,130 entries), one process at a time.

Builds a synthetic info dict shaped like mmdet3d's nuScenes trainval infos: the real keyframe's entry in
../shared/data/nuscenes-sample (numpy scalars and all) replicated to `--entries` entries with distinct tokens,
pickled at the real file's protocol (read from its PROTO opcode: 2, the default of open-mmlab/mmengine
mmengine/fileio/handlers/pickle_handler.py) into a temporary file. Each run reads it in a fresh child process, one
at a time, and reports wall and CPU seconds (CPU is the steadier number on a shared machine) and the child's peak
RSS; the JSON lines give the medians over `--repeats` runs of each reader and the ratios.

Baseline ("restricted"): the C `pickle.Unpickler` with a `find_class` allow-list of numpy's reconstructors, what
sqs/data/mmdet3d.py used before safe_pickle (commit d457d0a), copied below so it can still be measured.
"""

from __future__ import annotations

import argparse
import json
import pickle
import pickletools
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKL = ROOT.parent / "shared" / "data" / "nuscenes-sample" / "n015-2018-07-24-11-22-45+0800.pkl"
sys.path.insert(0, str(ROOT))

_ALLOWED = {  # the allow-list of the replaced reader
    ("_codecs", "encode"), ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy.core.multiarray", "scalar"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
}


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name}")


def protocol_of(path: Path) -> int:
    for op, arg, _ in pickletools.genops(path.read_bytes()):
        return arg if op.name == "PROTO" else 0
    return 0


def write_infos(path: Path, entries: int, protocol: int) -> dict:
    """The real infos with their one entry replicated `entries` times (fresh objects each, as a converter writes)."""
    from sqs.data.safe_pickle import load

    infos = load(PKL)
    entry = pickle.dumps(infos["data_list"][0], protocol=protocol)
    data_list = []
    for i in range(entries):
        e = pickle.loads(entry)
        e["token"] = f"{e['token'][:24]}{i:08d}"
        e["sample_idx"] = i
        data_list.append(e)
    infos["data_list"] = data_list
    with open(path, "wb") as f:
        pickle.dump(infos, f, protocol=protocol)
    return {"entries": entries, "bytes": path.stat().st_size, "protocol": protocol}


def read_once(reader: str, path: Path) -> dict:
    """In a child: read the file once; wall and CPU seconds (CPU is steadier on a shared machine), peak RSS."""
    t, cpu = time.perf_counter(), time.process_time()
    if reader == "safe":
        from sqs.data.safe_pickle import load

        infos = load(path)
    else:
        with open(path, "rb") as f:
            infos = RestrictedUnpickler(f).load()
    seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
    return {"seconds": seconds, "cpu_seconds": cpu, "peak_rss_mb": _peak_rss_mb(), "entries": len(infos["data_list"])}


def _peak_rss_mb() -> float:
    """VmHWM: unlike ru_maxrss it starts afresh at exec, so it is this child's own peak."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entries", type=int, default=28130)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--read", nargs=2, metavar=("READER", "FILE"), help=argparse.SUPPRESS)  # a child's job
    p.add_argument("--write", metavar="FILE", help=argparse.SUPPRESS)  # a child's job
    args = p.parse_args()
    if args.read:
        print(json.dumps(read_once(args.read[0], Path(args.read[1]))))
        return
    protocol = protocol_of(PKL)
    if args.write:
        print(json.dumps(write_infos(Path(args.write), args.entries, protocol)))
        return

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "nuscenes_infos_train.pkl"
        t = time.perf_counter()
        # Built in a child too, so this process holds none of it while the readers run.
        built = json.loads(subprocess.run([sys.executable, __file__, "--entries", str(args.entries), "--write",
                                           str(path)], check=True, capture_output=True, text=True).stdout)
        print(json.dumps({"bench": "info_pickle", "file": built, "real_file_protocol": protocol,
                          "build_seconds": round(time.perf_counter() - t, 1)}), flush=True)
        runs = {"restricted": [], "safe": []}
        for _ in range(args.repeats):
            for reader in runs:  # alternate, so load on a shared machine hits both alike
                out = subprocess.run([sys.executable, __file__, "--read", reader, str(path)], check=True,
                                     capture_output=True, text=True).stdout
                run = json.loads(out)
                assert run["entries"] == args.entries
                runs[reader].append(run)
                print(json.dumps({"reader": reader, **run}), flush=True)
        medians = {r: {k: statistics.median(x[k] for x in v) for k in ("seconds", "cpu_seconds")}
                   for r, v in runs.items()}
        for reader, v in runs.items():
            print(json.dumps({"reader": reader, "median_seconds": round(medians[reader]["seconds"], 2),
                              "median_cpu_seconds": round(medians[reader]["cpu_seconds"], 2),
                              "runs": [round(x["seconds"], 2) for x in v],
                              "peak_rss_mb": round(max(x["peak_rss_mb"] for x in v)), "entries": args.entries}))
        safe, restricted = medians["safe"], medians["restricted"]
        print(json.dumps({"ratio_safe_over_restricted": round(safe["seconds"] / restricted["seconds"], 2),
                          "cpu_ratio": round(safe["cpu_seconds"] / restricted["cpu_seconds"], 2),
                          "extra_seconds": round(safe["seconds"] - restricted["seconds"], 2)}))


if __name__ == "__main__":
    main()
