"""The SparseBEV-style detector: shapes, sampling geometry, gradients, and learning to find cars on synthetic data."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sqs.model.box_coder import decode_boxes, encode_boxes, grid_query_code, to_metric_code, to_query_code
from sqs.model.detector import SparseBEVDetector
from sqs.model.detector_config import PRESETS
from sqs.model.interaction import PretrainedQueries
from sqs.model.sparsebev import ScaleAdaptiveSelfAttention, sample_one_view, sample_points
from sqs.train.detection_loss import DetectionLoss, make_targets

TINY = PRESETS["tiny"]
H, W = 64, 176


def ring_cameras(b: int, n: int = 6, f: float = 60.0):
    """n pinhole cameras at the LiDAR origin looking outwards every 360/n degrees: (intrinsics, cam2lidar)."""
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]]).expand(b, n, 3, 3).clone()
    cam2lidar = torch.eye(4).repeat(b, n, 1, 1)
    for i in range(n):
        a = 2 * math.pi * i / n
        # camera x (right), y (down), z (forward) in the LiDAR frame
        cam2lidar[:, i, :3, :3] = torch.tensor([[math.sin(a), 0, math.cos(a)], [-math.cos(a), 0, math.sin(a)],
                                                [0, -1.0, 0]])  # fmt: skip
    return K, cam2lidar


def some_targets():
    return [
        {"labels": torch.tensor([0, 3]),
         "boxes": encode_boxes(torch.tensor([[10.0, 2, 0], [-5, 8, 1]]), torch.tensor([[2.0, 4.5, 1.6], [3, 11, 3.5]]),
                               torch.tensor([0.3, -1.0]), torch.tensor([[1.0, 0], [float("nan")] * 2]))},
        {"labels": torch.tensor([7]),
         "boxes": encode_boxes(torch.tensor([[3.0, -2, 0]]), torch.tensor([[0.7, 0.7, 1.7]]), torch.tensor([0.0]),
                               torch.zeros(1, 2))},
    ]  # fmt: skip


def pretrained_queries(b: int, g: int = 20, dims: int = 16, params: int = 14) -> PretrainedQueries:
    gen = torch.Generator().manual_seed(0)
    means = torch.rand(b, g, 3, generator=gen) * 40 - 20
    mask = torch.ones(b, g, dtype=torch.bool)
    mask[1, g // 2 :] = False
    return PretrainedQueries(torch.randn(b, g, dims, generator=gen), torch.rand(b, g, params, generator=gen), means,
                             mask)  # fmt: skip


def test_box_code_round_trip_and_grid():
    centers, sizes = torch.tensor([[1.0, -2, 0.5]]), torch.tensor([[2.0, 4.5, 1.6]])
    code = encode_boxes(centers, sizes, torch.tensor([2.5]), torch.tensor([[1.0, -1.0]]))
    c, s, y, v = decode_boxes(code)
    torch.testing.assert_close((c, s, y, v), (centers, sizes, torch.tensor([2.5]), torch.tensor([[1.0, -1.0]])))
    pc = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    torch.testing.assert_close(to_metric_code(to_query_code(code, pc), pc), code)
    grid = grid_query_code(900)
    assert grid.shape == (900, 10) and grid[:, :2].min() > 0 and grid[:, :2].max() < 1
    assert torch.all(grid[:, 2] == 0) and torch.all(grid[:, 5] == 1.5) and torch.all(grid[:, 8:] == 0)
    with pytest.raises(ValueError, match="square"):
        grid_query_code(50)


def test_sample_points_follow_box_size_and_yaw():
    code = encode_boxes(torch.tensor([[[10.0, 5.0, 1.0]]]), torch.tensor([[[2.0, 4.0, 1.5]]]),
                        torch.tensor([[math.pi / 2]]), torch.zeros(1, 1, 2))  # fmt: skip
    offsets = torch.tensor([[[[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, -0.5]]]])
    pts = sample_points(code, offsets)[0, 0]
    # Length 4 along the box's x, which the yaw turns onto +y; width 2 along its y, turned onto -x.
    torch.testing.assert_close(pts, torch.tensor([[10.0, 7.0, 1.0], [9.0, 5.0, 1.0], [10.0, 5.0, 0.25]]),
                               atol=1e-5, rtol=0)  # fmt: skip


def test_sampling_reads_the_first_camera_that_sees_the_point():
    b, n, c = 1, 6, 8
    K, cam2lidar = ring_cameras(b, n)
    from sqs.model.deformable import lidar_to_image, project

    lidar2img = lidar_to_image(K, cam2lidar)
    stride = 4
    fmap = torch.randn(b, n, c, H // stride, W // stride)
    # Points straight ahead of camera 0, between cameras 0 and 1 (seen by both), and above everything.
    points = torch.tensor([[10.0, 0.3, 0.2], [10 * math.cos(0.5), 10 * math.sin(0.5), 0.0], [0.0, 0.0, 50.0]])
    uv, valid = project(points.view(1, 1, 3, 3), lidar2img, (H, W))
    assert valid[0, :, 0, 1].sum() == 2 and valid[0, :, 0, 2].sum() == 0
    out = sample_one_view([fmap], [stride], points.view(1, 1, 1, 3, 3), lidar2img, (H, W), torch.ones(1, 1, 1, 3, 1),
                          num_groups=1)  # fmt: skip
    for j in range(2):
        view = int(valid[0, :, 0, j].to(torch.uint8).argmax())
        u, v = uv[0, view, 0, j]
        # Bilinear at feature-pixel coordinates (u / s - 0.5, v / s - 0.5), by hand.
        x, y = u / stride - 0.5, v / stride - 0.5
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        ax, ay = x - x0, y - y0
        m = fmap[0, view]
        expected = ((1 - ax) * (1 - ay) * m[:, y0, x0] + ax * (1 - ay) * m[:, y0, x0 + 1]
                    + (1 - ax) * ay * m[:, y0 + 1, x0] + ax * ay * m[:, y0 + 1, x0 + 1])  # fmt: skip
        torch.testing.assert_close(out[0, 0, 0, j], expected, atol=1e-5, rtol=1e-5)
    assert torch.all(out[0, 0, 0, 2] == 0)  # no camera sees it: zeros
    # Groups read their own channels: two groups of 4 channels give the single group's halves.
    out2 = sample_one_view([fmap], [stride], points.view(1, 1, 1, 3, 3).expand(1, 1, 2, 3, 3), lidar2img, (H, W),
                           torch.ones(1, 1, 2, 3, 1), num_groups=2)  # fmt: skip
    torch.testing.assert_close(out2.transpose(2, 3).flatten(3), out[:, :, 0], atol=1e-5, rtol=1e-5)


def test_scale_adaptive_attention_is_local_when_tau_is_large():
    torch.manual_seed(0)
    sasa = ScaleAdaptiveSelfAttention(16, num_heads=2, dropout=0.0).eval()
    x = torch.randn(1, 5, 16)
    centers = torch.tensor([[[0.0, 0], [0.5, 0], [50, 0], [60, 0], [80, 0]]])
    with torch.no_grad():
        sasa.gen_tau.bias.fill_(50.0)  # -50 per metre: each query sees (almost) only itself
        out = sasa(x, centers)
        v = F.linear(x, *[p[32:] for p in (sasa.attention.in_proj_weight, sasa.attention.in_proj_bias)])
        alone = x + sasa.attention.out_proj(v)
    torch.testing.assert_close(out[0, 2:], alone[0, 2:], atol=1e-4, rtol=1e-4)
    blocked = torch.zeros(5, 5, dtype=torch.bool)
    blocked[:, 0] = True
    blocked[0, 0] = False
    with torch.no_grad():
        sasa.gen_tau.bias.fill_(0.0)
        a = sasa(x, centers, blocked)
        x2 = x.clone()
        x2[0, 0] += 1.0
        b = sasa(x2, centers, blocked)
    torch.testing.assert_close(a[0, 1:], b[0, 1:])  # nobody else sees query 0


@pytest.mark.parametrize("interaction", [False, True])
def test_shapes_and_gradients(interaction):
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, interaction=dataclasses.replace(TINY.interaction, enabled=interaction,
                                                                    gaussian_dims=16, param_dims=14,
                                                                    layers=(1,) if interaction else ()))  # fmt: skip
    model = SparseBEVDetector(cfg).train()
    b = 2
    images = torch.randint(0, 255, (b, 6, H, W, 3), dtype=torch.uint8)
    K, cam2lidar = ring_cameras(b)
    targets = some_targets()
    pre = pretrained_queries(b) if interaction else None
    out = model(images, K, cam2lidar, targets, pre)
    q, m = cfg.num_queries, cfg.denoising_groups * 2
    assert out.logits.shape == (cfg.num_layers, b, q, 10) and out.boxes.shape == (cfg.num_layers, b, q, 10)
    assert out.dn_logits.shape == (cfg.num_layers, b, m, 10) and out.denoising.valid.sum() == cfg.denoising_groups * 3
    losses = DetectionLoss()(out, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert all(n.startswith("backbone.") for n in frozen)  # frozen_stages=1: the stem and layer1
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert missing == []
    model.eval()
    with torch.no_grad():
        out = model(images, K, cam2lidar, pretrained=pre)
    assert out.dn_logits is None and out.logits.shape == (cfg.num_layers, b, q, 10)
    dets = model.predict(out)
    assert len(dets) == b and set(dets[0]) == {"centers", "sizes", "yaws", "velocities", "scores", "labels"}
    assert all(len(d["scores"]) <= cfg.max_detections for d in dets)


def test_interaction_needs_the_exported_queries():
    interaction = dataclasses.replace(TINY.interaction, enabled=True, gaussian_dims=16)
    model = SparseBEVDetector(dataclasses.replace(TINY, interaction=interaction)).eval()
    K, cam2lidar = ring_cameras(1)
    with pytest.raises(ValueError, match="exported queries"):
        model(torch.zeros(1, 6, H, W, 3, dtype=torch.uint8), K, cam2lidar)


def test_predict_keeps_the_best_scores_inside_the_range():
    model = SparseBEVDetector(dataclasses.replace(TINY, max_detections=3)).eval()
    logits = torch.full((1, 1, 4, 10), -10.0)
    logits[0, 0, 0, 2], logits[0, 0, 1, 0], logits[0, 0, 2, 5], logits[0, 0, 3, 1] = 3.0, 2.0, 1.0, 4.0
    boxes = encode_boxes(torch.tensor([[1.0, 1, 0], [2, 2, 0], [3, 3, 0], [99, 0, 0]]), torch.ones(4, 3),
                         torch.zeros(4), torch.zeros(4, 2))[None, None]  # fmt: skip
    from sqs.model.detector import DetectorOutput

    det = model.predict(DetectorOutput(logits, boxes))[0]
    # Top 3 by score are queries 3 (out of range: dropped), 0 and 1.
    assert det["labels"].tolist() == [2, 0] and torch.allclose(det["centers"][:, 0], torch.tensor([1.0, 2.0]))


# -- learning on synthetic data ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_shards(ray_session, tmp_path_factory):
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("det")
    write_dataset(root / "nus", scenes=1, samples_per_scene=4, seed=0, image_size=(90, 160))
    ingest(root / "nus", "nuscenes", root / "ds", image_size=(H, W), progress=False)
    return root / "ds"


def test_a_few_hundred_steps_find_cars(synthetic_shards):
    """Overfit 4 synthetic keyframes (frozen random backbone, features cached; FPN + decoder train), then evaluate
    on the same keyframes with the nuScenes metrics: a clearly non-zero car AP shows the whole chain learns."""
    from sqs.data.dataset import ShardDataset
    from sqs.eval.detection import evaluate, load_ground_truth
    from sqs.eval.nuscenes_json import sample_results

    torch.manual_seed(0)
    ds = ShardDataset(synthetic_shards)
    cfg = TINY
    model = SparseBEVDetector(cfg)
    items = [ds[i] for i in range(len(ds))]
    targets = [make_targets(it["boxes"], cfg.pc_range, torch.tensor(r["box_num_lidar_pts"]))
               for it, r in zip(items, ds.rows)]  # fmt: skip
    assert all((t["labels"] == 0).sum() >= 5 for t in targets)  # cars to find
    model.backbone.eval()
    with torch.no_grad():  # the frozen backbone's features, computed once
        cache = [model.backbone((it["images"].permute(0, 3, 1, 2).float() / 255 - model.pixel_mean) / model.pixel_std)
                 for it in items]  # fmt: skip
    params = [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("backbone.")]
    opt = torch.optim.AdamW(params, lr=2e-3, weight_decay=0.01)
    criterion = DetectionLoss()

    def run(i, train):
        levels = [level[None] for level in model.fpn(cache[i])]
        it = items[i]
        return model.decode(levels, it["intrinsics"][None].float(), it["cam2lidar"][None].float(), (H, W),
                            [targets[i]] if train else None)  # fmt: skip

    model.train()
    model.backbone.eval()
    first = None
    for step in range(300):
        i = step % len(items)
        loss = criterion(run(i, True), [targets[i]])
        first = first if first is not None else loss["loss"].item()
        opt.zero_grad()
        loss["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 35)
        opt.step()
    assert loss["loss"].item() < 0.6 * first

    model.eval()
    results = {}
    with torch.no_grad():
        for i, it in enumerate(items):
            d = {k: v.numpy() for k, v in model.predict(run(i, False))[0].items()}
            results[it["token"]] = sample_results(it["token"], d["centers"], d["sizes"], d["yaws"], d["velocities"],
                                                  d["scores"], d["labels"], it["lidar2ego"].numpy(),
                                                  it["ego2global"].numpy())  # fmt: skip
    metrics = evaluate(results, load_ground_truth(synthetic_shards, tokens=[it["token"] for it in items]))
    car = metrics["per_class"]["car"]
    assert car["num_gt"] >= 20
    assert car["AP"][4.0] > 0.2 and car["mAP"] > 0.05, car["AP"]
    assert car["trans_err"] < 1.5
    assert np.isfinite(metrics["NDS"]) and metrics["NDS"] > 0.05


def test_fit_the_sqs_variant_and_evaluate(synthetic_shards, tmp_path):
    """The `sqs` variant under Ray Train: a (random) pre-trained model exported for real, its backbone and FPN
    loaded, the interaction reading the exported queries; then inference, the results JSON and the metrics."""
    import json

    from ray.train import ScalingConfig

    from sqs.eval.detection import evaluate, load_ground_truth, read_annotation_extras
    from sqs.eval.nuscenes_json import check_results
    from sqs.infer.export import export
    from sqs.infer.export_config import ExportConfig
    from sqs.infer.predict_detection import predict
    from sqs.model.pretrainer import SQSPretrainer
    from sqs.model.pretrainer_config import ModelConfig
    from sqs.train.finetune_detection import DETECTION, load_trained
    from sqs.train.finetune_detection_config import DetectionFinetuneConfig
    from sqs.train.loop import fit

    pre = tmp_path / "pretrain"
    pre.mkdir()
    pcfg = ModelConfig(depth=18, backbone_norm="batch", frozen_stages=0, embed_dims=32, num_gaussians=64,
                       sh_degree=None, num_layers=1, ffn_dims=32, scale_range=(0.1, 2.0),
                       image_size=(H, W))  # fmt: skip
    torch.manual_seed(0)
    torch.save(SQSPretrainer(pcfg).state_dict(), pre / "model.pt")
    pre_config = {"pretrain": {"model": dataclasses.asdict(pcfg), "input_size": [H, W]}}
    (pre / "config.json").write_text(json.dumps(pre_config))
    export(pre, synthetic_shards, tmp_path / "export", ExportConfig(alpha_thresh=0.0, flip_views=False))

    cfg = DetectionFinetuneConfig(preset="tiny", mode="sqs", steps=3, checkpoint_every=2, flip_prob=0.5)
    out = tmp_path / "finetune"
    summary = fit(DETECTION, cfg, str(synthetic_shards), str(tmp_path / "export"), out,
                  scaling_config=ScalingConfig(num_workers=1), storage_path=str(tmp_path / "work"))  # fmt: skip
    assert summary["step"] == 3 and summary["loaded_export_backbone"] and summary["loaded_export_fpn"]
    assert np.isfinite(summary["loss"])
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [1, 2, 3]
    subset = json.loads((out / "labelled_samples.json").read_text())
    assert subset["fraction"] == 1.0 and len(subset["tokens"]) == 4 and not (out / "previews").exists()

    model, config = load_trained(out)
    assert model.cfg.interaction.enabled and model.cfg.interaction.gaussian_dims == 32
    assert config["finetune"]["mode"] == "sqs"
    results = predict(model, synthetic_shards, export_dir=tmp_path / "export")
    check_results({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                            "use_external": False}, "results": results})  # fmt: skip
    gt = load_ground_truth(synthetic_shards, annotations=read_annotation_extras(synthetic_shards.parent / "nus",
                                                                                  "v1.0-mini"))  # fmt: skip
    assert set(results) == set(gt.tokens)
    assert any(a for b in gt.boxes.values() for a in b.attributes)  # the tables' attributes reached the GT
    metrics = evaluate(results, gt)
    assert 0.0 <= metrics["NDS"] <= 1.0 and 0.0 <= metrics["mAP"] <= 1.0
