"""Did the pre-training learn the scene? The frozen network against the floors a network that ignores its images
reaches, and the geometry of its Gaussians (the measures are sqs/eval/scene_geometry.py's).

`evaluate_pretrain` runs a pretrain output on the held-out split and on a fixed subset of the train split (every
`train_stride`-th sample up to `max_samples`), renders as the loss does (sqs/train/reconstruction_loss.py) and
reports, per split:

- the network's depth L1 / AbsRel and PSNR at the render size, beside the image-blind floors: the best constant
  depth and colour and the per-pixel median depth (all three fitted on the train subset), and the network's own
  mean render over the split's samples;
- the Gaussians' position spread across samples; the opacity-weighted share within one voxel of the sample's own
  surfaces, of another scene's, of an untrained network's Gaussians (same seed, same architecture) and of random
  points; a linear probe of "this Gaussian is on a surface" fitted on the train subset, scored (ROC AUC) on the
  held-out split, from positions only, positions + the pre-trained query features, positions + an untrained
  network's.

and the three gates of the amortised test (docs/results.md, "Does pre-training learn the scene?"), each a value,
a threshold and whether it passes:
- depth: held-out L1 / the better image-blind floor's (the per-pixel median, the own mean render) <= 0.75;
- surface: own-scene share - other-scene share >= 0.15;
- probe: AUC with pre-trained features - the better of positions only and an untrained network's features >= 0.03
  (an untrained network's queries already carry its anchors' positions: on the demo they add 0.07 AUC alone).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from sqs.data.dataset import ShardDataset
from sqs.data.resize import network_inputs, resize_images
from sqs.eval import scene_geometry as sg
from sqs.infer.export import read_pretrained
from sqs.model.pretrainer import SQSPretrainer
from sqs.train.reconstruction_loss import downsample_depth, render_views
from sqs.train.reconstruction_loss_config import LossConfig

log = logging.getLogger("sqs.infer.evaluate_pretrain")

GATES = {"depth": 0.75, "surface": 0.15, "probe": 0.03}
PROBE_ROWS = 20_000  # Gaussians the probe is fitted on at most (a random subset, seeded)


@dataclass
class Views:
    """One split's renders and Gaussians, S samples of N cameras at the render size h x w.

    depth, target_depth (S, N, h, w) metres (0 = no return); alpha (S, N, h, w) the render's accumulated opacity;
    rgb, target_rgb (S, N, h, w, 3) in [0, 1];
    means (S, K, 3) metres; opacities (S, K); queries (S, K, D); grids: S (X, Y, Z) bool surface grids; scenes: S
    scene names.
    """

    depth: Tensor
    alpha: Tensor
    rgb: Tensor
    target_depth: Tensor
    target_rgb: Tensor
    means: Tensor
    opacities: Tensor
    queries: Tensor
    grids: list[Tensor]
    scenes: list[str]


def evenly(count: int, cap: int) -> list[int]:
    """Up to `cap` positions spread evenly over range(count), first included."""
    if count <= cap:
        return list(range(count))
    return [round(i * (count - 1) / (cap - 1)) for i in range(cap)] if cap > 1 else [0]


@torch.no_grad()
def run_network(model: SQSPretrainer, dataset: ShardDataset, positions: list[int], input_size,
                loss: LossConfig) -> Views:
    """Run `model` (eval mode) on the samples at `positions` of `dataset`, one at a time."""
    parts: dict[str, list] = {k: [] for k in Views.__dataclass_fields__}
    for i in positions:
        s = dataset[i]
        batch = {k: s[k][None] for k in ("images", "depth", "intrinsics", "cam2lidar")}
        images, intrinsics = network_inputs(batch["images"], batch["intrinsics"], tuple(input_size))
        out = model(images, intrinsics, batch["cam2lidar"])
        g = out.gaussians
        render = render_views(g, batch["intrinsics"], batch["cam2lidar"], tuple(batch["images"].shape[2:4]), loss)
        parts["depth"].append(render.depth[0])
        parts["alpha"].append(render.alpha[0])
        parts["rgb"].append(render.rgb[0].clamp(0, 1))
        parts["target_depth"].append(downsample_depth(batch["depth"][0], loss.render_size, loss.depth_range))
        parts["target_rgb"].append(resize_images(batch["images"], loss.render_size)[0])
        parts["means"].append(g.means[0])
        parts["opacities"].append(g.opacities[0])
        parts["queries"].append(out.queries[0])
        parts["grids"].append(sg.surface_grid(s.get("occupancy"), s["depth"], s["intrinsics"], s["cam2lidar"]))
        parts["scenes"].append(dataset.rows[i]["scene"])
    stacked = {k: torch.stack(v) for k, v in parts.items() if k not in ("grids", "scenes")}
    return Views(**stacked, grids=parts["grids"], scenes=parts["scenes"])


def image_figures(views: Views, train: Views) -> dict:
    """The network's depth and colour on `views` beside the image-blind floors fitted on `train`."""
    target = views.target_depth
    n = target.shape[0]
    constant = sg.best_constant_depth(train.target_depth)
    median = sg.per_pixel_median_depth(train.target_depth)
    mean_depth = sg.mean_over_samples(views.depth)
    colour = sg.best_constant_colour(train.target_rgb)
    return {
        "samples": n,
        "network": {**sg.depth_errors(views.depth, target), "psnr": sg.psnr_db(views.rgb, views.target_rgb),
                    **sg.coverage(views.depth, views.alpha, target)},
        "constant_depth": {**sg.depth_errors(torch.full_like(target, constant), target), "value_m": constant},
        "per_pixel_median": sg.depth_errors(median.expand_as(target), target),
        "mean_render": {**sg.depth_errors(mean_depth.expand_as(target), target),
                        "psnr": sg.psnr_db(sg.mean_over_samples(views.rgb).expand_as(views.rgb), views.target_rgb)},
        "constant_colour": {"psnr": sg.psnr_db(colour.expand_as(views.target_rgb), views.target_rgb)},
    }  # fmt: skip


def other_scene_grid(index: int, views: Views, pool: Views) -> Tensor | None:
    """The surface grid of the first sample of `pool` from a scene other than sample `index` of `views`."""
    for grid, scene in zip(pool.grids, pool.scenes):
        if scene != views.scenes[index]:
            return grid
    return None


def mean_share(means: Tensor, opacities: Tensor, grids: list[Tensor | None]) -> float:
    """The mean over samples of the opacity-weighted surface share; NaN when no sample has a grid."""
    shares = [sg.surface_share(m, o, g) for m, o, g in zip(means, opacities, grids) if g is not None]
    return sum(shares) / len(shares) if shares else float("nan")


def probe_rows(views: Views, pc_range, with_queries: bool) -> tuple[Tensor, Tensor]:
    """Every Gaussian of every sample as one row: (P, F) features, (P,) bool "within a voxel of its surfaces"."""
    feats, labels = [], []
    for means, queries, grid in zip(views.means, views.queries, views.grids):
        f = sg.position_features(means, pc_range)
        feats.append(torch.cat([f, queries], -1) if with_queries else f)
        labels.append(sg.near_surface(means, grid))
    return torch.cat(feats), torch.cat(labels)


def probe(train: Views, val: Views, pc_range, with_queries: bool, seed: int) -> float:
    x, y = probe_rows(train, pc_range, with_queries)
    if len(y) > PROBE_ROWS:
        keep = torch.randperm(len(y), generator=torch.Generator().manual_seed(seed))[:PROBE_ROWS]
        x, y = x[keep], y[keep]
    vx, vy = probe_rows(val, pc_range, with_queries)
    return sg.probe_auc(x, y, vx, vy)


def geometry_figures(val: Views, train: Views, untrained_val: Views, untrained_train: Views, pc_range,
                     seed: int) -> dict:  # fmt: skip
    """Where the Gaussians are on the held-out split (spread, surface shares, probe AUCs) and their surface shares
    on the train subset."""
    lo, hi = torch.tensor(pc_range[:3]), torch.tensor(pc_range[3:])
    g = torch.Generator().manual_seed(seed)
    random_means = lo + torch.rand(val.means.shape, generator=g) * (hi - lo)
    others = [other_scene_grid(i, val, train) for i in range(len(val.scenes))]
    train_others = [other_scene_grid(i, train, train) for i in range(len(train.scenes))]
    return {
        "position_spread_m": sg.position_spread(val.means) if len(val.scenes) > 1 else float("nan"),
        "surface_share": {
            "own": mean_share(val.means, val.opacities, val.grids),
            "other_scene": mean_share(val.means, val.opacities, others),
            "untrained": mean_share(untrained_val.means, untrained_val.opacities, untrained_val.grids),
            "random": mean_share(random_means, torch.ones(random_means.shape[:2]), val.grids),
        },
        # The same on the train subset: what a recipe may be chosen by (the held-out figures may not).
        "train_surface_share": {
            "own": mean_share(train.means, train.opacities, train.grids),
            "other_scene": mean_share(train.means, train.opacities, train_others),
        },
        "probe_auc": {
            "position": probe(train, val, pc_range, False, seed),
            "pretrained": probe(train, val, pc_range, True, seed),
            "untrained": probe(untrained_train, untrained_val, pc_range, True, seed),
        },
    }


def gates(val_figures: dict, geometry: dict) -> dict:
    """The amortised gate's three tests on the held-out figures (see the module docstring)."""
    floor = min(val_figures["per_pixel_median"]["l1"], val_figures["mean_render"]["l1"])
    share, auc = geometry["surface_share"], geometry["probe_auc"]
    values = {"depth": val_figures["network"]["l1"] / floor, "surface": share["own"] - share["other_scene"],
              "probe": auc["pretrained"] - max(auc["position"], auc["untrained"])}
    out = {}
    for name, value in values.items():
        threshold = GATES[name]
        passed = value <= threshold if name == "depth" else value >= threshold
        out[name] = {"value": value, "threshold": threshold, "passed": bool(passed) if value == value else False}
    return out


def evaluate_pretrain(pretrain_dir: str | Path, dataset_dir: str | Path, loss: LossConfig, seed: int = 0,
                      max_samples: int = 16, split: str = "val", progress=None) -> dict:  # fmt: skip
    """The frozen pre-trained network of `pretrain_dir` on `dataset_dir`'s `split` and a train subset (see the
    module docstring). `loss` gives the render size, depth range and renderer. Returns JSON-ready figures."""
    say = progress or log.info
    state, model_cfg, input_size = read_pretrained(pretrain_dir)
    input_size = input_size or model_cfg.image_size
    pc_range = model_cfg.pc_range
    val_set, train_set = ShardDataset(dataset_dir, split=split), ShardDataset(dataset_dir, split="train")
    val_pos, train_pos = evenly(len(val_set), max_samples), evenly(len(train_set), max_samples)

    def views_of(model):
        model.eval()
        return (run_network(model, val_set, val_pos, input_size, loss),
                run_network(model, train_set, train_pos, input_size, loss))

    trained = SQSPretrainer(model_cfg)
    trained.load_state_dict(state)
    say(f"evaluate_pretrain: the pre-trained network on {len(val_pos)} {split} and {len(train_pos)} train samples")
    val, train = views_of(trained)
    torch.manual_seed(seed)
    say("evaluate_pretrain: the same network untrained")
    untrained_val, untrained_train = views_of(SQSPretrainer(model_cfg))
    figures = {split: image_figures(val, train), "train": image_figures(train, train)}
    geometry = geometry_figures(val, train, untrained_val, untrained_train, pc_range, seed)
    result = {"split": split, **figures, "geometry": geometry, "gates": gates(figures[split], geometry)}
    return nan_to_none(result)


def nan_to_none(value):
    """JSON has no NaN: every NaN float in nested dicts and lists becomes None."""
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [nan_to_none(v) for v in value]
    return None if isinstance(value, float) and value != value else value
