"""The paper's recipe as configured: weights a paper run cannot forget, both occupancy baselines beside SQS,
pre-training on part of the data (nested, seeded), and GaussianFormer's photometric distortion."""

from pathlib import Path

import numpy as np
import pytest
import torch

from sqs.config import PipelineError
from sqs.pipeline.graph import load
from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig
from sqs.train.labels import label_subset
from sqs.train.photometric import distort, distort_cameras, draw_params, hsv_to_rgb, rgb_to_hsv
from sqs.train.photometric_config import PhotometricConfig
from sqs.train.pretrain_config import PretrainConfig
from sqs.train.samples import data_subset

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def test_a_paper_run_without_backbone_weights_fails_when_the_pipeline_loads():
    with pytest.raises(PipelineError, match=r"stages\.pretrain: pretrain\.backbone_weights: the 'paper' preset"):
        load(PIPELINES / "nuscenes-occupancy.toml", overrides=['pretrain.backbone_weights=""'])
    graph = load(PIPELINES / "nuscenes-occupancy.toml", overrides=['pretrain.backbone_weights="random"'])
    assert graph.nodes["pretrain"].params["backbone_weights"] == "random"
    with pytest.raises(ValueError, match=r"finetune_occupancy\.backbone_weights"):
        OccupancyFinetuneConfig(preset="paper_gs144000")
    assert OccupancyFinetuneConfig(preset="demo").backbone_weights == ""  # the demo's random start needs no word


def test_the_occupancy_pipeline_runs_both_baselines_beside_sqs_from_fcos3d():
    graph = load(PIPELINES / "nuscenes-occupancy.toml")
    fine = {n.variant["finetune_occupancy"]: n.params for n in graph.nodes.values() if n.kind == "finetune_occupancy"}
    assert set(fine) == {"scratch", "gs144000", "sqs"}
    assert fine["gs144000"]["mode"] == "scratch" and fine["gs144000"]["model"]["num_gaussians"] == 144_000
    assert tuple(fine["gs144000"]["model"]["scale_range"]) == (0.08, 0.32)
    assert fine["scratch"]["model"]["num_gaussians"] == 25_600
    pre = graph.nodes["pretrain"].params
    for params in (pre, *fine.values()):
        assert params["backbone_weights"] == "checkpoints/r101_dcn_fcos3d_pretrain.pth"
        assert (params["backbone_format"], params["backbone_weights_style"]) == ("mmdet", "caffe")
        assert tuple(params["backbone_weights_dcn"]) == (False, False, True, True)
        assert params["model"]["backbone_style"] == "caffe"
    assert all(p["photometric"]["enabled"] for p in fine.values())
    evaluated = {n.variant["finetune_occupancy"] for n in graph.nodes.values() if n.kind == "evaluate_occupancy"}
    assert evaluated == set(fine)


def test_data_subsets_are_seeded_and_nested():
    quarter, half = data_subset(1000, 0.25, 3), data_subset(1000, 0.5, 3)
    assert len(quarter) == 250 and len(half) == 500 and set(quarter) <= set(half)
    assert data_subset(1000, 0.25, 3) == quarter and data_subset(1000, 0.25, 4) != quarter
    assert quarter == label_subset(1000, 0.25, 3)  # pre-training's quarter is fine-tuning's quarter
    every4, every2 = data_subset(1001, 1.0, 0, interval=4), data_subset(1001, 1.0, 0, interval=2)
    assert every4 == list(range(0, 1001, 4)) and set(every4) <= set(every2)
    assert set(data_subset(1001, 0.5, 0, interval=4)) <= set(every4)
    cfg = PretrainConfig(data_fraction=0.5, data_seed=1, load_interval=2)
    assert cfg.sample_positions(100) == data_subset(100, 0.5, 1, 2) and len(cfg.sample_positions(100)) == 25
    with pytest.raises(ValueError, match=r"pretrain\.label_fraction: pre-training reads no labels"):
        PretrainConfig(label_fraction=0.5)


def test_distortion_parameters_follow_the_reference_probabilities_and_ranges():
    cfg = PhotometricConfig(enabled=True)
    rng = np.random.default_rng(0)
    draws = [draw_params(cfg, rng) for _ in range(4000)]
    rate = lambda f: np.mean([f(p) for p in draws])  # noqa: E731
    assert rate(lambda p: p.brightness is not None) == pytest.approx(0.5, abs=0.03)
    assert rate(lambda p: p.contrast_first) == pytest.approx(0.5, abs=0.03)
    assert rate(lambda p: p.contrast is not None) == pytest.approx(0.5, abs=0.03)
    assert rate(lambda p: p.saturation is not None) == pytest.approx(0.5, abs=0.03)
    assert rate(lambda p: p.hue is not None) == pytest.approx(0.5, abs=0.03)
    assert rate(lambda p: p.permutation is not None) == pytest.approx(0.5, abs=0.03)
    values = lambda name: [getattr(p, name) for p in draws if getattr(p, name) is not None]  # noqa: E731
    assert -32 <= min(values("brightness")) < -30 and 30 < max(values("brightness")) <= 32
    assert 0.5 <= min(values("contrast")) < 0.52 and 1.48 < max(values("contrast")) <= 1.5
    assert 0.5 <= min(values("saturation")) and max(values("saturation")) <= 1.5
    assert -18 <= min(values("hue")) < -17 and 17 < max(values("hue")) <= 18


def test_distortion_steps_and_seeding():
    pixel = torch.tensor([[[200.0, 100.0, 50.0]]])
    from sqs.train.photometric import DistortionParams as P

    none = P(None, True, None, None, None, None)
    torch.testing.assert_close(distort(pixel, P(10.0, True, None, None, None, None)), pixel + 10)
    torch.testing.assert_close(distort(pixel, P(10.0, True, 2.0, None, None, None)), (pixel + 10) * 2)  # first
    torch.testing.assert_close(distort(pixel, none), pixel)
    torch.testing.assert_close(distort(pixel, P(None, False, None, None, None, (2, 1, 0))), pixel.flip(-1))
    # HSV: S of (200, 100, 50) is 0.75, V 200, H 20 degrees; a 120-degree hue turn maps red onto green.
    torch.testing.assert_close(rgb_to_hsv(pixel), torch.tensor([[[20.0, 0.75, 200.0]]]))
    torch.testing.assert_close(hsv_to_rgb(rgb_to_hsv(pixel)), pixel)
    red = torch.tensor([[[255.0, 0.0, 0.0]]])
    torch.testing.assert_close(distort(red, P(None, True, None, None, 120.0, None)), torch.tensor([[[0.0, 255.0, 0.0]]]))
    grey = distort(pixel, P(None, True, None, 0.0, None, None))  # saturation x 0: a grey of the value
    torch.testing.assert_close(grey, torch.full_like(pixel, 200.0))
    # The HSV round trip runs whatever was drawn, as GaussianFormer's: (10, 5, 2) - 30 = (-20, -25, -28) has V -20,
    # S = 8 / |-20| = 0.4, H = 60 x 3 / 8 = 22.5 degrees, and comes back as (V, V(1 - S(1 - H/60)), V(1 - S)) =
    # (-20, -15, -12), what OpenCV's float BGR -> HSV -> BGR gives, not the (-20, -25, -28) it went in as.
    dark = distort(torch.tensor([[[10.0, 5.0, 2.0]]]), P(-30.0, True, None, None, None, None))
    torch.testing.assert_close(dark, torch.tensor([[[-20.0, -15.0, -12.0]]]))
    # Per camera, seeded by (seed, epoch, position, camera): the same call repeats, cameras and epochs differ.
    cams = torch.randint(0, 256, (6, 4, 5, 3), dtype=torch.uint8)
    cfg = PhotometricConfig(enabled=True)
    a, b = distort_cameras(cams, cfg, 0, 0, 7), distort_cameras(cams, cfg, 0, 0, 7)
    assert torch.equal(a, b) and a.dtype == torch.float32
    assert not torch.equal(a, distort_cameras(cams, cfg, 0, 1, 7))
    changed = [not torch.allclose(a[c], cams[c].float() / 255) for c in range(6)]
    assert any(changed)


class FakeShards:
    """What TrainingSamples reads of a ShardDataset: items by position, their rows, set_epoch."""

    root = "fake"

    def __init__(self, n: int):
        g = torch.Generator().manual_seed(0)
        self.items = [{"images": torch.randint(0, 256, (2, 4, 6, 3), dtype=torch.uint8, generator=g),
                       "intrinsics": torch.eye(3).expand(2, 3, 3), "cam2lidar": torch.eye(4).expand(2, 4, 4),
                       "occupancy": torch.zeros(2, 2, 2, dtype=torch.uint8), "token": f"t{i}", "flipped": False}
                      for i in range(n)]  # fmt: skip
        self.rows = [{"shard": "s", "row": i} for i in range(n)]
        self.epoch = 0

    def __getitem__(self, i):
        return dict(self.items[i])

    def set_epoch(self, epoch):
        self.epoch = epoch


def test_occupancy_samples_distort_each_camera_when_the_recipe_says_so():
    from sqs.train.finetune_occupancy import OCCUPANCY

    shards = FakeShards(3)
    paper = OccupancyFinetuneConfig(preset="demo", photometric={"enabled": True})
    samples = OCCUPANCY.samples(paper, shards, [0, 2], None, model=None)
    item = samples[1]
    assert item["images"].dtype == torch.float32
    torch.testing.assert_close(item["images"], distort_cameras(shards.items[2]["images"], paper.photometric, 0, 0, 2))
    samples.set_epoch(1)
    assert not torch.equal(samples[1]["images"], item["images"])  # a new draw each epoch
    plain = OCCUPANCY.samples(OccupancyFinetuneConfig(preset="demo"), shards, [0, 2], None, model=None)
    assert torch.equal(plain[1]["images"], shards.items[2]["images"])  # the demo: flips only
    assert plain.collate([plain[0], plain[1]])["images"].shape == (2, 2, 4, 6, 3)
