"""Fine-tuning keeps what pre-training learnt (issue 27 item 5): every recipe trains the image backbone at the
paper's ratio of the paper's peak LR scaled to its batch, scratch included, and the optimiser really gives the
backbone's parameters that LR; a branch that starts from random weights freezes none of them."""

import dataclasses
from pathlib import Path

import pytest
import torch

from sqs.model.backbone import FrozenBatchNorm2d
from sqs.model.detector import SparseBEVDetector
from sqs.pipeline.graph import load
from sqs.train.finetune_detection import DETECTION
from sqs.train.finetune_detection_config import PAPER_PRESETS
from sqs.train.finetune_detection_config import PRESETS as DETECTION_PRESETS
from sqs.train.finetune_detection_config import DetectionFinetuneConfig
from sqs.train.finetune_occupancy import OCCUPANCY
from sqs.train.finetune_occupancy_config import PRESETS as OCCUPANCY_PRESETS
from sqs.train.finetune_occupancy_config import OccupancyFinetuneConfig
from sqs.train.loop import make_optimizer
from sqs.train.optim import Schedule, set_lr

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
# The upstream ratio of each recipe: 0.1 (GaussianFormer's misc.py, SparseBEV's R50 configs), except SparseBEV's
# configs/r101_nuimg_1408x512.py, whose img_backbone lr_mult is 0.2.
EXPECTED_MULT = {"r101_1408x512": 0.2}
FINETUNE_KINDS = ("finetune_occupancy", "finetune_detection")


def expected(preset: str) -> float:
    return EXPECTED_MULT.get(preset, 0.1)


def paper_lr(batch_size: int) -> float:
    return 2e-4 * batch_size / 8  # 2e-4 at a global batch of 8, scaled linearly


@pytest.mark.parametrize("presets", [OCCUPANCY_PRESETS, DETECTION_PRESETS], ids=["occupancy", "detection"])
def test_every_preset_trains_the_backbone_at_the_papers_ratio_of_the_papers_lr(presets):
    for name, cfg in presets.items():
        assert cfg.backbone_lr_mult == expected(name), name
        assert cfg.lr == pytest.approx(paper_lr(cfg.batch_size), rel=1e-12), name
        assert cfg.warmup_init_lr <= cfg.lr, name


@pytest.mark.parametrize("path", sorted(PIPELINES.glob("*.toml")), ids=lambda p: p.name)
def test_every_pipelines_fine_tuning_keeps_the_ratio(path):
    """Every fine-tuning node of every pipeline, each branch as resolved (scratch included): the backbone at the
    paper's ratio, and the paper's peak LR unless the pipeline file sets its own (the demo's 100 steps do)."""
    import tomllib

    stages = tomllib.loads(path.read_text())["stages"]
    graph = load(path)
    nodes = [n for n in graph.nodes.values() if n.kind in FINETUNE_KINDS]
    for node in nodes:
        p = node.params
        assert p["backbone_lr_mult"] == expected(p["preset"]), (path.name, node.id)
        if "lr" not in stages[node.stage]:
            assert p["lr"] == pytest.approx(paper_lr(p["batch_size"]), rel=1e-12), (path.name, node.id)


def _backbone_lrs(model, cfg, step: int) -> tuple[set[float], set[float], int]:
    """(LRs of the groups holding backbone parameters, LRs of the others, trainable backbone parameters seen)."""
    optimizer = make_optimizer(DETECTION if hasattr(model, "init_boxes") else OCCUPANCY, cfg, model)
    set_lr(optimizer, Schedule(cfg.lr, cfg.warmup_steps, 100, cfg.warmup_init_lr, cfg.min_lr_ratio)(step))
    backbone = {id(p) for p in model.backbone.parameters() if p.requires_grad}
    inside, outside, seen = set(), set(), 0
    for group in optimizer.param_groups:
        ids = {id(p) for p in group["params"]}
        assert not ids & backbone or ids <= backbone, group["name"]  # no group mixes backbone and the rest
        (inside if ids & backbone else outside).add(group["lr"])
        seen += len(ids & backbone)
    return inside, outside, seen


@pytest.mark.parametrize("step", [0, 40])  # in the warm-up, then on the cosine
def test_the_optimiser_gives_backbone_parameters_a_tenth_of_the_base_lr(step):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    detection = DetectionFinetuneConfig(preset="tiny", mode="scratch", warmup_steps=20)
    occupancy = OccupancyFinetuneConfig(preset="demo", mode="scratch", warmup_steps=20,
                                        model={"num_gaussians": 50, "embed_dims": 32, "ffn_dims": 32})
    for head, cfg in ((DETECTION, detection), (OCCUPANCY, occupancy)):
        model, _ = head.build(cfg, None)
        base = Schedule(cfg.lr, cfg.warmup_steps, 100, cfg.warmup_init_lr, cfg.min_lr_ratio)(step)
        inside, outside, seen = _backbone_lrs(model, cfg, step)
        assert seen == sum(1 for p in model.backbone.parameters() if p.requires_grad) > 0
        assert len(inside) == 1 and inside.pop() == pytest.approx(0.1 * base, rel=1e-12), head.name
        assert any(lr == pytest.approx(base, rel=1e-12) for lr in outside), head.name  # "rest" (and the offsets)


@pytest.mark.parametrize("name", ["demo", "tiny"])
def test_a_detection_branch_from_random_weights_trains_its_whole_backbone(name):
    """The demo's scratch branch has no checkpoint: a frozen stem would stay random, so nothing is frozen, and the
    SQS branch, built from the same configuration, trains exactly the layers it loads."""
    cfg = DETECTION_PRESETS[name]
    assert cfg.initial_weights() is None
    scratch, sqs = (DETECTION.model_config(DetectionFinetuneConfig(preset=name, mode=m), None)
                    for m in ("scratch", "backbone"))
    fields = ("depth", "backbone_norm", "frozen_stages")
    assert [getattr(scratch, f) for f in fields] == [getattr(sqs, f) for f in fields]
    assert (scratch.frozen_stages, scratch.backbone_norm) == (0, "batch")
    if name == "tiny":  # building the demo detector is slower and shows nothing more
        model, _ = DETECTION.build(DetectionFinetuneConfig(preset=name, mode="scratch"), None)
        assert all(p.requires_grad for p in model.backbone.parameters())
        assert not any(isinstance(m, FrozenBatchNorm2d) for m in model.backbone.modules())


def test_the_paper_detection_recipes_train_batchnorm_affine_with_fixed_statistics():
    """SparseBEV's configs: frozen_stages=1 and BatchNorm with requires_grad=True, norm_eval=True, in both branches
    (the SQS branch's backbone is the pre-training's, loaded into the same network)."""
    for name in PAPER_PRESETS:
        model = DETECTION_PRESETS[name].model
        assert (model.backbone_norm, model.frozen_stages) == ("batch_eval", 1), name
    tiny = dataclasses.replace(DETECTION_PRESETS["tiny"].model, backbone_norm="batch_eval", frozen_stages=1)
    detector = SparseBEVDetector(tiny).train()  # what the loop calls
    norms = [m for m in detector.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert norms and not any(m.training for m in norms) and detector.layers[0].training
    trainable = {n for n, p in detector.backbone.named_parameters() if p.requires_grad}
    assert "layer2.0.bn1.weight" in trainable
    assert "layer1.0.bn1.weight" not in trainable and "bn1.weight" not in trainable  # frozen_stages=1
