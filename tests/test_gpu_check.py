"""bench/gpu_check.sh cannot rot: its CPU dry run (`--cpu-dry-run`: every part of the GPU check on CPU at tiny
sizes) runs each part, and every part reports; a bad argument is a usage error."""

import json
import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_cpu_dry_run_runs_every_part_and_each_reports(tmp_path):
    env = dict(os.environ, OUT=str(tmp_path))
    done = subprocess.run(["bash", "bench/gpu_check.sh", "--cpu-dry-run"], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [json.loads(line) for line in (tmp_path / "summary.jsonl").read_text().splitlines()]
    by_part = {}
    for line in lines:
        by_part.setdefault(line["part"], []).append(line)
    for name in ("env", "dcn", "steps", "pretrain_timing", "parity"):
        ends = [line for line in by_part[name] if "rc" in line]
        assert ends and ends[-1]["rc"] == "0", (name, (tmp_path / f"{name}.log").read_text()[-2000:])
    assert not [line for line in lines if "error" in line], [line for line in lines if "error" in line]
    steps = by_part["training_step"]
    assert {s["precision"] for s in steps} == {"fp32", "fp16"}
    assert all(s["finite_grads"] and not s["bad_terms"] and s["moved"] > 0.5 for s in steps)
    assert {(t["variant"]) for t in by_part["pretrain_timing"] if "variant" in t} == {"plain", "fitted"}
    parity = by_part["renderer_parity"][0]
    assert parity["depth"]["q999"] == 0.0 and parity["means"]["cos"] > 0.9999  # torch against itself
    assert by_part["dcn_parity"] and all(d["rel_l2"] < 1e-6 for d in by_part["dcn_parity"])
    assert by_part["done"]


def test_an_unknown_argument_is_a_usage_error():
    done = subprocess.run(["bash", "bench/gpu_check.sh", "--gpu"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 2 and "usage" in done.stderr
