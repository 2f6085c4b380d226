"""A bench against a baseline commit, in one run: the bench script alternates between the baseline's `sqs` and
this checkout's, and every figure is reported beside its baseline with the ratio.

    python bench/compare.py --baseline a0deeb6 [--runs 3] -- bench/pretrain.py --skip-workers --data /tmp/d
    python bench/compare.py --baseline a0deeb6 -- bench/finetune.py --steps 8 --data /tmp/f

The baseline is `git archive REV sqs` unpacked into a temporary folder; the same bench script (this checkout's)
imports it through $SQS_SOURCE. Runs alternate baseline, current, baseline, ... so that a change in the
machine's load falls on both. Prints the bench's own JSON lines tagged "side": "baseline" | "current", then
one "comparison" line per line kind and figure: the medians over the runs and baseline / current (for a time,
the speed-up). Pass `--data` to the bench so that both sides read the same data, made once.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    """The CPU's model name with its family and model numbers (a virtual machine may name only the vendor's line:
    "AMD EPYC", family 25 model 1 is Zen 3), or what the platform says."""
    info = Path("/proc/cpuinfo")
    fields = {}
    for line in info.read_text().splitlines() if info.exists() else []:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    if "model name" not in fields:
        return platform.processor()
    return f"{fields['model name']} (family {fields.get('cpu family', '?')}, model {fields.get('model', '?')})"


def unpack(rev: str, folder: Path) -> Path:
    archive = subprocess.run(["git", "archive", rev, "sqs"], cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return folder


def run_bench(command: list[str], source: Path) -> list[dict]:
    env = dict(os.environ, SQS_SOURCE=str(source))
    out = subprocess.run([sys.executable, *command], cwd=ROOT, env=env, check=True, capture_output=True, text=True)
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def kind(row: dict) -> tuple:
    """What identifies a line across runs: its fields other than the measured (float) ones."""
    return tuple(sorted((k, json.dumps(v)) for k, v in row.items() if not isinstance(v, float)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="git revision measured as the baseline")
    parser.add_argument("--runs", type=int, default=3, help="runs of the bench per side")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- SCRIPT [ARGS]")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    rev = subprocess.run(["git", "rev-parse", "--short", args.baseline], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()  # fmt: skip
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    # kind -> figure -> side -> the runs' values
    figures: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    with tempfile.TemporaryDirectory(prefix="sqs-baseline-") as tmp:
        sources = {"baseline": unpack(rev, Path(tmp)), "current": ROOT}
        for run in range(args.runs):
            for side, source in sources.items():
                for row in run_bench(command, source):
                    print(json.dumps(dict(row, side=side, run=run)), flush=True)
                    for name, value in row.items():
                        if isinstance(value, float):
                            figures[kind(row)][name][side].append(value)
    for key, by_name in figures.items():
        for name, sides in by_name.items():
            base, cur = statistics.median(sides["baseline"]), statistics.median(sides["current"])
            fields = {k: json.loads(v) for k, v in key}
            print(json.dumps({**fields, "bench": "comparison", "of": fields.get("bench"), "figure": name,
                              "baseline_rev": rev,
                              "current_rev": head.strip() + ("+" if _dirty() else ""), "runs": args.runs,
                              "baseline": round(base, 4), "current": round(cur, 4),
                              "baseline_over_current": round(base / cur, 3) if cur else None,
                              "baseline_runs": sides["baseline"], "current_runs": sides["current"],
                              "cpu": cpu_model(), "cores": os.cpu_count()}), flush=True)  # fmt: skip


def _dirty() -> bool:
    status = subprocess.run(["git", "status", "--porcelain", "sqs"], cwd=ROOT, capture_output=True, text=True)
    return bool(status.stdout.strip())


if __name__ == "__main__":
    main()
