"""What SparseBEV's shared feature table saves: the bytes autograd keeps for backward in one detector forward,
with the channels-last table built once per forward (today) and once per decoder layer and frame (before).

    python bench/sparsebev_table.py [--cases tiny,tiny_4f,demo_2f,paper_r50_8f_decoder] [--threads 1]

Prints JSON lines: one per case, then one `table_estimate` line per `paper` detector preset of detection
fine-tuning (no forward: the table's size from the preset's shapes, and what num_layers x T copies of it were).

Each case runs the detector's training forward (images -> logits of every step, no denoising targets) twice on
the same weights and inputs under bench/memory.py's `SavedBytes` (the bytes of the distinct storages autograd
saves, parameters excluded; backward does not run): `after`, the code as it is, where
SparseBEVDetector.decode builds `feature_table` once and hands it to every layer and frame; `before`, the path
it replaced (`previous_forward` below, the AdaptiveSampling.forward of before issue 29, with the detector's
shared table switched off): each layer's sampling built a table per frame from that frame's maps. The model
equals in both (`max_abs_diff` of the logits and boxes, which tests/test_hot_loops.py holds at float
tolerance, gradients included).

The last case, `paper_r50_8f_decoder`, is the paper's R50 8-frame detector (detection fine-tuning's `paper`
model: 256 x 704, 8 frames x 6 cameras, 6 steps, 900 queries, D = 256) decoding random FPN levels of its shapes:
its backbone on 48 images would take this CPU minutes, and the table is the decoder's.

Fields: saved_mib_before / saved_mib_after (the largest count during the forward, backbone included; null for
the decoder-only case),
decoder_saved_mib_before / _after (the decoder alone, on feature maps that need gradients, as the backbone's
output does in training), ratio = before / after of each, table_mib (one table: Σ_l B T N H_l W_l D x bytes),
seconds_before / seconds_after (the hooked forward on this machine's CPU; not a GPU figure).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import torch  # noqa: E402

from memory import SavedBytes, cameras  # noqa: E402

MIB = 1 << 20
CAMERAS = 6
# name -> (detector preset, changes, decoder only): tiny-to-medium detectors a CPU runs in seconds, then the
# paper's R50 8-frame detector's decoder on random FPN levels of its size (its backbone on 48 images is minutes).
CASES = {
    "tiny": ("tiny", {}, False),
    "tiny_4f": ("tiny", {"num_frames": 4}, False),
    "demo_2f": ("demo", {"num_frames": 2, "image_size": (128, 352)}, False),
    "paper_r50_8f_decoder": ("paper", {"num_frames": 8, "grad_checkpoint": True}, True),
}


def previous_forward(self, queries, box_code, feature_maps, lidar2img, image_hw, time_diff=None, table=None):
    """AdaptiveSampling.forward as it was before issue 29: every call (every decoder layer) and every frame
    builds its own channels-last table from its maps (sample_one_view without a table); `table` is ignored."""
    from sqs.model.sparsebev import sample_one_view, sample_points

    b, q = queries.shape[:2]
    g, p, num_levels = self.num_groups, self.num_points, len(self.strides)
    offsets = self.sampling_offset(queries).view(b, q, g * p, 3)
    points = sample_points(box_code, offsets).view(b, q, g, p, 3)
    weights = self.scale_weights(queries).view(b, q, g, p, num_levels).softmax(dim=-1)
    if time_diff is None:
        return sample_one_view(feature_maps, self.strides, points, lidar2img, image_hw, weights, g)
    frames = time_diff.shape[1]
    cameras = lidar2img.shape[1] // frames
    velocity = box_code[..., 8:10].detach()  # (B, Q, 2) m/s
    out = []
    for t in range(frames):
        shift = velocity * time_diff[:, t, None, None].to(velocity.dtype)  # (B, Q, 2) metres
        moved = torch.cat([points[..., :2] - shift[:, :, None, None], points[..., 2:]], dim=-1)
        cams = slice(t * cameras, (t + 1) * cameras)
        out.append(sample_one_view([f[:, cams] for f in feature_maps], self.strides, moved, lidar2img[:, cams],
                                   image_hw, weights, g))  # fmt: skip
    return torch.cat(out, dim=3)


@contextlib.contextmanager
def previous_path():
    """The detector as it sampled before issue 29 (see previous_forward)."""
    from sqs.model import detector, sparsebev

    with mock.patch.object(sparsebev.AdaptiveSampling, "forward", previous_forward), \
            mock.patch.object(detector, "feature_table", lambda maps, groups: None):  # fmt: skip
        yield


def build(preset: str, changes: dict, seed: int = 0):
    """(SparseBEVDetector in training mode, inputs: images, intrinsics, cam2lidar, time_diff) for one sample of
    six cameras per frame at the config's image_size."""
    from sqs.model.detector import SparseBEVDetector
    from sqs.model.detector_config import PRESETS

    cfg = dataclasses.replace(PRESETS[preset], denoising_groups=0, grid_mask_prob=0.0, **changes)
    torch.manual_seed(seed)
    model = SparseBEVDetector(cfg).train()
    hw, frames = tuple(cfg.image_size), cfg.num_frames
    intrinsics, cam2lidar = cameras(hw)
    g = torch.Generator().manual_seed(seed + 1)
    images = torch.randint(0, 256, (1, frames * CAMERAS, *hw, 3), dtype=torch.uint8, generator=g)
    time_diff = torch.arange(frames, dtype=torch.float32)[None] * 0.5 if frames > 1 else None
    return model, (images, intrinsics.repeat(1, frames, 1, 1), cam2lidar.repeat(1, frames, 1, 1), time_diff)


def saved(model, run) -> tuple[int, float, object]:
    """(peak saved bytes, seconds, output) of run() under SavedBytes; the same dropout draws every time."""
    counter = SavedBytes(model)
    torch.manual_seed(123)
    start = time.perf_counter()
    with counter.hooks():
        out = run()
    return counter.peak, time.perf_counter() - start, out


def table_bytes(model, images_hw, cameras_total: int) -> int:
    """One feature table's bytes: Σ_l cameras H_l W_l D float32 (levels of the FPN's strides, ceil-divided)."""
    cfg = model.cfg
    h, w = images_hw
    pixels = sum(-(-h // s) * -(-w // s) for s in cfg.fpn_strides)
    return 4 * cameras_total * pixels * cfg.embed_dims


def measure(name: str, preset: str, changes: dict, decoder_only: bool = False) -> dict:
    model, (images, intrinsics, cam2lidar, time_diff) = build(preset, changes)
    if decoder_only:  # random levels of the FPN's shapes
        h, w = images.shape[2:4]
        g = torch.Generator().manual_seed(2)
        maps = [torch.randn(1, images.shape[1], model.cfg.embed_dims, -(-h // s), -(-w // s), generator=g)
                for s in model.cfg.fpn_strides]  # fmt: skip
    else:
        with torch.no_grad():
            maps = model.encode_images(images)

    def whole():
        out = model(images, intrinsics, cam2lidar, time_diff=time_diff)
        return torch.cat([out.logits.flatten(), out.boxes.flatten()])

    def decoder():
        leaves = [m.detach().requires_grad_() for m in maps]
        out = model.decode(leaves, intrinsics, cam2lidar, images.shape[2:4], time_diff=time_diff)
        return torch.cat([out.logits.flatten(), out.boxes.flatten()])

    measured = decoder if decoder_only else whole
    after, t_after, out_after = saved(model, measured)
    dec_after = after if decoder_only else saved(model, decoder)[0]
    with previous_path():
        before, t_before, out_before = saved(model, measured)
        dec_before = before if decoder_only else saved(model, decoder)[0]
    cfg = model.cfg
    if decoder_only:
        before = after = None
    return {"bench": "sparsebev_table", "case": name, "preset": preset, "image_hw": list(cfg.image_size),
            "frames": cfg.num_frames, "cameras": CAMERAS, "layers": cfg.num_layers, "embed_dims": cfg.embed_dims,
            "queries": cfg.num_queries,
            "table_mib": round(table_bytes(model, cfg.image_size, CAMERAS * cfg.num_frames) / MIB, 2),
            "saved_mib_before": before and round(before / MIB, 2), "saved_mib_after": after and round(after / MIB, 2),
            "ratio": before and round(before / after, 3),
            "decoder_saved_mib_before": round(dec_before / MIB, 2),
            "decoder_saved_mib_after": round(dec_after / MIB, 2), "decoder_ratio": round(dec_before / dec_after, 3),
            "max_abs_diff": float((out_after - out_before).detach().abs().max()),
            "seconds_before": round(t_before, 2), "seconds_after": round(t_after, 2),
            "threads": torch.get_num_threads()}  # fmt: skip


def paper_estimates() -> list[dict]:
    """The table's size for every `paper` detection preset (no forward): one table, and the num_layers x T
    copies the previous path saved."""
    from sqs.train import finetune_detection_config as det

    out = []
    for name in det.PAPER_PRESETS:
        cfg = det.PRESETS[name].model
        h, w = cfg.image_size
        pixels = sum(-(-h // s) * -(-w // s) for s in cfg.fpn_strides)
        one = 4 * CAMERAS * cfg.num_frames * pixels * cfg.embed_dims
        out.append({"bench": "sparsebev_table", "table_estimate": name, "image_hw": [h, w],
                    "frames": cfg.num_frames, "layers": cfg.num_layers, "table_gib": round(one / (1 << 30), 3),
                    "saved_gib_before": round(one * cfg.num_layers / (1 << 30), 3),
                    "saved_gib_after": round(one / (1 << 30), 3)})  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for name in args.cases.split(","):
        print(json.dumps(measure(name, *CASES[name])), flush=True)
    for line in paper_estimates():
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
