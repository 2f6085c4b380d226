"""Activation memory of one training step of every `paper` preset at full size, batch 1, beside the GPUs the
cluster files name.

    python bench/memory.py [--only NAME ...] [--variants plain,fitted]

Prints JSON lines: one per (preset, variant), then one per GPU the cluster files provision.

Presets are picked up by name: every preset whose name starts with "paper" in pre-training's and occupancy
fine-tuning's PRESETS, detection fine-tuning's PAPER_PRESETS (SparseBEV's rows), and every "paper*"
DetectorConfig preset not already one of those (`paper_cases`); a new preset is measured without a line here.
Fine-tunings are built in
the `sqs` mode (query interaction on), reading a synthetic export of the paper pre-training's size (25,600
Gaussians, none filtered: the upper bound).

Variants: `plain` is the preset as written; `fitted` turns on the memory savers, backbone gradient
checkpointing (`grad_checkpoint`) and chunked deformable sampling (`sampling_chunk` = FITTED_CHUNK Gaussians,
recomputed in backward), on models that have them.

How it measures. The `meta` device cannot run these models (the neighbour search, the sparse convolution's
voxel hashing and the renderer's tile lists depend on the values), so the step runs on CPU at full size with
real tensors under `torch.autograd.graph.saved_tensors_hooks` (`SavedBytes`): the pack hook counts the bytes of
each distinct storage autograd saves (parameters and buffers excluded) and hands the graph a token instead of
the tensor, so the forward never holds what it saves (a step whose saved tensors would fill 30 GiB runs in a
few) while the count follows the graph: a token dies with the graph node that holds it, exactly when the tensor
would have been freed. Backward does not run. Inputs of checkpointed regions are saved through the hook
(torch.utils.checkpoint saves them with an autograd function), so the `fitted` figure counts them; what a region
recomputes in backward lives one region at a time and is given separately where it is large (one sampling
chunk: `recompute_gib`). A checkpointed backbone block's recomputation is not counted: at 864 x 1600 on six
cameras the largest (a layer2 bottleneck of ResNet-101; layer1 is frozen and saves nothing) holds about
0.6 GiB while backward passes through it.

Fields: saved_gib (the largest count during the forward, loss included; saved_at_loss_gib: the count when the
loss is ready, what backward starts from), state_gib (weights, gradients and AdamW's two
moments: 16 bytes per trainable parameter, 4 per frozen one), estimate_gib = saved + state + recompute, the
GPU peak before allocator slack and the backward's transient gradients; forward_rss_gib (this process's peak
resident memory during the hooked forward: the forward's own transient tensors, weights and inputs);
seconds (the hooked forward on this machine's CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

GIB = 1 << 30
FITTED_CHUNK = 4096  # Gaussians per deformable sampling chunk in the `fitted` variant
EXPORT_GAUSSIANS = 25_600  # the synthetic export's Gaussians per sample (paper pre-training's K, unfiltered)
CAMERAS = 6
BOXES = 40  # ground-truth boxes of the synthetic detection sample (nuScenes keyframes: about 40 on average)
# GPU memory (GiB) of the instance families and products the cluster files may name.
GPUS = {"g5": ("A10G", 24), "g6": ("L4", 24), "g6e": ("L40S", 48), "p3": ("V100", 16), "p4d": ("A100", 40),
        "p4de": ("A100", 80), "p5": ("H100", 80), "p5e": ("H200", 141)}  # fmt: skip


@dataclass
class Case:
    """One preset to measure: `stage` (pretrain | finetune_occupancy | finetune_detection), its preset `name`,
    the resolved stage configuration `cfg` (in the `sqs` mode for fine-tunings)."""

    stage: str
    name: str
    cfg: object

    @property
    def label(self) -> str:
        return f"{self.stage}:{self.name}"


def paper_cases() -> list[Case]:
    """Every `paper*` preset of the three training stages (see the module docstring)."""
    from sqs.model import detector_config
    from sqs.train import finetune_detection_config as det
    from sqs.train import finetune_occupancy_config as occ
    from sqs.train import pretrain_config as pre

    cases = [Case("pretrain", n, c) for n, c in pre.PRESETS.items() if n.startswith("paper")]
    random = {"mode": "sqs", "backbone_weights": "random"}  # the paper presets name checkpoints; shapes suffice here
    cases += [Case("finetune_occupancy", n, occ.OccupancyFinetuneConfig(preset=n, **random))
              for n in occ.PRESETS if n.startswith("paper")]  # fmt: skip
    detection = [Case("finetune_detection", n, det.DetectionFinetuneConfig(preset=n, **random))
                 for n in det.PRESETS if n in det.PAPER_PRESETS]  # fmt: skip
    models = [c.cfg.model for c in detection]
    for n, model in detector_config.PRESETS.items():
        if n.startswith("paper") and model not in models and n not in det.PRESETS:
            detection.append(Case("finetune_detection", n, det.DetectionFinetuneConfig(preset="paper", model=model,
                                                                                      **random)))  # fmt: skip
    return cases + detection


def fitted(case: Case) -> Case | None:
    """The case with the memory savers on, or None where its model has none (the detector)."""
    if case.stage == "finetune_detection":
        return None
    model = dataclasses.replace(case.cfg.model, grad_checkpoint=True, sampling_chunk=FITTED_CHUNK)
    return Case(case.stage, case.name, dataclasses.replace(case.cfg, model=model))


# -- a full-size synthetic sample ------------------------------------------------------------------------------


def image_size(case: Case) -> tuple[int, int]:
    return tuple(case.cfg.input_size) if getattr(case.cfg, "input_size", None) else tuple(case.cfg.model.image_size)


def cameras(hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """nuScenes' six-camera rig (sqs/data/synthetic/rig.py) at (H, W): intrinsics (1, 6, 3, 3), cam2lidar
    (1, 6, 4, 4), float32."""
    from sqs.data.synthetic.rig import CAMERAS as CHANNELS
    from sqs.data.synthetic.rig import LIDAR, make_rig

    rig = make_rig(np.random.default_rng(0), hw)
    lidar2ego_inv = np.linalg.inv(rig[LIDAR].sensor2ego)
    intrinsics = np.stack([rig[c].intrinsics for c in CHANNELS])
    cam2lidar = np.stack([lidar2ego_inv @ rig[c].sensor2ego for c in CHANNELS])
    return torch.tensor(intrinsics, dtype=torch.float32)[None], torch.tensor(cam2lidar, dtype=torch.float32)[None]


def pretrained_queries(pc_range, dims: int = 128, param_dims: int = 59):
    """A synthetic export of EXPORT_GAUSSIANS Gaussians spread over `pc_range` (PretrainedQueries, batch 1)."""
    from sqs.model.interaction import PretrainedQueries

    g = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    means = lo + torch.rand(1, EXPORT_GAUSSIANS, 3, generator=g) * (hi - lo)
    return PretrainedQueries(feats=torch.randn(1, EXPORT_GAUSSIANS, dims, generator=g),
                             params=torch.rand(1, EXPORT_GAUSSIANS, param_dims, generator=g), means=means,
                             mask=torch.ones(1, EXPORT_GAUSSIANS, dtype=torch.bool))  # fmt: skip


def build(case: Case):
    """(model in training mode, step(model, batch) -> (terms, output), a full-size batch of one sample)."""
    torch.manual_seed(0)
    hw = image_size(case)
    intrinsics, cam2lidar = cameras(hw)
    g = torch.Generator().manual_seed(1)
    batch = {"images": torch.randint(0, 256, (1, CAMERAS, *hw, 3), dtype=torch.uint8, generator=g),
             "intrinsics": intrinsics, "cam2lidar": cam2lidar}  # fmt: skip
    meta = {"feature_dims": 128, "param_dims": 59, "pc_range": (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)}
    if case.stage == "pretrain":
        from sqs.train.pretrain import RECONSTRUCTION as head

        model, _ = head.build(case.cfg)
        depth = torch.rand(1, CAMERAS, *hw, generator=g) * 60  # about 4 % of the pixels with a LiDAR return
        batch["depth"] = depth * (torch.rand(1, CAMERAS, *hw, generator=g) < 0.04)
    elif case.stage == "finetune_occupancy":
        from sqs.data.surroundocc import GRID
        from sqs.model.occupancy_model import OccupancyModel
        from sqs.train.finetune_occupancy import OCCUPANCY as head

        model = OccupancyModel(head.model_config(case.cfg, meta))
        labels = torch.randint(1, 17, GRID, generator=g, dtype=torch.uint8)
        batch["occupancy"] = (labels * (torch.rand(GRID, generator=g) < 0.1)).to(torch.uint8)[None]
        batch["pretrained"] = pretrained_queries(meta["pc_range"])
    else:
        from sqs.model.box_coder import encode_boxes
        from sqs.model.detector import SparseBEVDetector
        from sqs.train.finetune_detection import DETECTION as head

        model = SparseBEVDetector(head.model_config(case.cfg, meta))
        frames = model.cfg.num_frames  # the keyframe and its past frames, each with the six cameras
        if frames > 1:
            batch["images"] = torch.randint(0, 256, (1, frames * CAMERAS, *hw, 3), dtype=torch.uint8, generator=g)
            batch["intrinsics"] = intrinsics.repeat(1, frames, 1, 1)
            batch["cam2lidar"] = cam2lidar.repeat(1, frames, 1, 1)
            batch["time_diff"] = torch.arange(frames, dtype=torch.float32)[None] * 0.5  # the test interval's
        centers = (torch.rand(BOXES, 3, generator=g) - 0.5) * torch.tensor([80.0, 80.0, 2.0])
        sizes = torch.rand(BOXES, 3, generator=g) * 3 + 0.5
        yaws = torch.rand(BOXES, generator=g) * 6.28
        boxes = encode_boxes(centers, sizes, yaws, torch.zeros(BOXES, 2))
        batch["targets"] = [{"labels": torch.randint(0, 10, (BOXES,), generator=g), "boxes": boxes}]
        batch["pretrained"] = pretrained_queries(meta["pc_range"])
    return model.train(), head.losses(case.cfg, model), batch


# -- the measurement -------------------------------------------------------------------------------------------


class SavedBytes:
    """saved_tensors_hooks that count the bytes of the distinct storages autograd keeps for backward, for as
    long as the graph keeps them, without keeping any (so backward cannot run under it).

    pack returns a token in place of the tensor; the graph holds the token exactly as long as it would have held
    the tensor, and the token's end takes its storage's bytes off the count when no other token of that storage
    is left. Parameters and buffers are not counted. A storage is known by its address and a weak reference:
    once the storage itself is freed, a new one at the same address is another storage. `peak` is the largest
    count during the forward, `live` the count now.
    """

    def __init__(self, model: torch.nn.Module):
        from torch.multiprocessing.reductions import StorageWeakRef

        self._weak = StorageWeakRef
        self.params = {p.untyped_storage().data_ptr() for p in model.parameters()}
        self.params |= {b.untyped_storage().data_ptr() for b in model.buffers()}
        self.current: dict[int, tuple[int, object]] = {}  # address -> (generation, weak ref)
        self.tokens: dict[tuple[int, int], list[int]] = {}  # (address, generation) -> [tokens, bytes]
        self.live = self.peak = 0

    def pack(self, t: torch.Tensor):
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr in self.params or storage.nbytes() == 0:
            return None
        gen, weak = self.current.get(ptr, (-1, None))
        if weak is None or weak.expired():  # a new storage (possibly at a freed one's address)
            gen += 1
            self.current[ptr] = (gen, self._weak(storage))
        entry = self.tokens.setdefault((ptr, gen), [0, storage.nbytes()])
        if entry[0] == 0:
            self.live += entry[1]
            self.peak = max(self.peak, self.live)
        entry[0] += 1
        return _Token(self, (ptr, gen))

    def release(self, key: tuple[int, int]) -> None:
        entry = self.tokens[key]
        entry[0] -= 1
        if entry[0] == 0:
            self.live -= entry[1]

    def hooks(self):
        return torch.autograd.graph.saved_tensors_hooks(self.pack, lambda _: None)


class _Token:
    """What the graph holds in place of a saved tensor (SavedBytes)."""

    __slots__ = ("counter", "key")

    def __init__(self, counter: SavedBytes, key: tuple[int, int]):
        self.counter, self.key = counter, key

    def __del__(self):
        self.counter.release(self.key)


def state_bytes(model: torch.nn.Module) -> int:
    """Weights + gradients + AdamW moments of the trainable parameters, weights of the frozen ones."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return 16 * trainable + 4 * frozen


def recompute_bytes(case: Case) -> int:
    """What one chunked sampling region holds while backward recomputes it: its samples, float32 (the module
    docstring of sqs/model/deformable.py)."""
    m = case.cfg.model
    if case.stage == "finetune_detection" or not m.sampling_chunk:
        return 0
    points = len(m.fixed_points) + m.num_learnable_points
    return 4 * CAMERAS * len(m.fpn_strides) * m.embed_dims * min(m.sampling_chunk, m.num_gaussians) * points


def measure(case: Case, variant: str) -> dict:
    """One hooked forward of `case` (see the module docstring); the JSON line's fields."""
    torch.set_num_threads(1)
    model, step, batch = build(case)
    counter = SavedBytes(model)
    start = time.perf_counter()
    with counter.hooks():
        terms, _ = step(model, batch)
    seconds = time.perf_counter() - start
    if not torch.isfinite(terms["loss"]):
        raise RuntimeError(f"{case.label}: non-finite loss {terms['loss']}")
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    saved, state, again = counter.peak, state_bytes(model), recompute_bytes(case)
    m = case.cfg.model
    return {"bench": "memory", "preset": case.label, "variant": variant, "image_hw": list(image_size(case)),
            "gaussians": getattr(m, "num_gaussians", None), "queries": getattr(m, "num_queries", None),
            "params": sum(p.numel() for p in model.parameters()), "trainable": trainable,
            "saved_gib": round(saved / GIB, 2), "saved_at_loss_gib": round(counter.live / GIB, 2),
            "state_gib": round(state / GIB, 2),
            "recompute_gib": round(again / GIB, 2), "estimate_gib": round((saved + state + again) / GIB, 2),
            "forward_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20), 2),
            "seconds": round(seconds, 1)}  # fmt: skip


def cluster_gpus(root: Path = ROOT) -> list[dict]:
    """The GPU instance types the cluster files name (`InstanceType:` of cluster/*.yaml worker types with GPUs,
    and `nvidia.com/gpu.product` selectors), with their GPU memory."""
    out = []
    for path in sorted((root / "cluster").glob("*.yaml")):
        text = path.read_text()
        for match in re.finditer(r"InstanceType:\s*([\w.]+)", text):
            family = match.group(1).split(".")[0]
            if family in GPUS:
                name, gib = GPUS[family]
                out.append({"bench": "memory_gpu", "file": f"cluster/{path.name}", "instance": match.group(1),
                            "gpu": name, "gpu_gib": gib})  # fmt: skip
        for match in re.finditer(r"nvidia\.com/gpu\.product[\"']?\s*[:=]\s*[\"']?([\w.-]+)", text):
            out.append({"bench": "memory_gpu", "file": f"cluster/{path.name}", "instance": None,
                        "gpu": match.group(1), "gpu_gib": None})  # fmt: skip
        if "nvidia.com/gpu" in text and not any(o["file"] == f"cluster/{path.name}" for o in out):
            out.append({"bench": "memory_gpu", "file": f"cluster/{path.name}", "instance": None,
                        "gpu": "any (nvidia.com/gpu, no product selector)", "gpu_gib": None})  # fmt: skip
    return out


def variants_of(case: Case, names: list[str]) -> list[tuple[str, Case]]:
    out = []
    for name in names:
        chosen = case if name == "plain" else fitted(case)
        if chosen is not None:
            out.append((name, chosen))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", default=None, help="preset labels (stage:name) to measure")
    parser.add_argument("--variants", default="plain,fitted")
    parser.add_argument("--one", nargs=2, metavar=("LABEL", "VARIANT"), help=argparse.SUPPRESS)  # child process
    args = parser.parse_args()
    cases = {c.label: c for c in paper_cases()}
    if args.one:
        label, variant = args.one
        print(json.dumps(measure(dict(variants_of(cases[label], [variant]))[variant], variant)), flush=True)
        return
    for label, case in cases.items():
        if args.only and label not in args.only:
            continue
        for variant, _ in variants_of(case, args.variants.split(",")):
            # One process per measurement: its peak RSS is its own.
            run = subprocess.run([sys.executable, __file__, "--one", label, variant], capture_output=True, text=True)
            if run.returncode:
                print(json.dumps({"bench": "memory", "preset": label, "variant": variant, "error":
                                  run.stderr.strip().splitlines()[-1] if run.stderr.strip() else run.returncode}))
            else:
                print(run.stdout.strip(), flush=True)
    for gpu in cluster_gpus():
        print(json.dumps(gpu), flush=True)


if __name__ == "__main__":
    main()
