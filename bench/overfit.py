"""The overfit gate at the demo's size: one sample, the demo model, as many steps as it takes (sqs/train/overfit.py).

    python bench/overfit.py --data DIR [--steps 400] [--every 25] [--set model.num_gaussians=4000 ...]

DIR is an ingest output (`sqs ingest --out DIR`); its first train sample is fitted. Prints one JSON line per
point of the curve (step, seconds, loss, psnr, depth_abs_rel, surface_share), then a summary: the first step
that passes the gate (PSNR >= 24 dB, AbsRel <= 0.15, surface share >= 0.5) or null, and the seconds it took.
One torch thread (`--threads`). `--set` overrides fields of the demo pre-training preset, as `sqs run --set` does
(dotted keys, TOML values).
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from sqs.config import from_table  # noqa: E402
from sqs.data.dataset import ShardDataset  # noqa: E402
from sqs.train.overfit import GATE, overfit  # noqa: E402
from sqs.train.pretrain_config import PretrainConfig  # noqa: E402


def overrides(pairs: list[str]) -> dict:
    """["model.num_gaussians=4000", "lr=2e-3"] -> {"model": {"num_gaussians": 4000}, "lr": 0.002}."""
    table: dict = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        *parents, leaf = key.split(".")
        node = table
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = tomllib.loads(f"v = {value}")["v"]
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sample", type=int, default=0, help="index in the train split")
    parser.add_argument("--set", action="append", default=[], dest="sets")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = from_table(PretrainConfig, {"preset": "demo", **overrides(args.sets)}, "overfit")
    sample = ShardDataset(args.data, split="train")[args.sample]
    first_pass = None

    def show(point):
        nonlocal first_pass
        if first_pass is None and point.passes():
            first_pass = point
        print(json.dumps(point.__dict__), flush=True)

    curve = overfit(cfg, sample, args.steps, args.every, progress=show)
    print(json.dumps({"summary": True, "gate": GATE, "token": sample["token"], "steps": args.steps,
                      "num_gaussians": cfg.model.num_gaussians, "render_size": list(cfg.loss.render_size),
                      "passed_at_step": first_pass.step if first_pass else None,
                      "passed_at_s": round(first_pass.seconds, 1) if first_pass else None,
                      "final": curve[-1].__dict__, "sets": args.sets}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
