"""The FPN's levels as mmdet builds them (mmdet/models/necks/fpn.py): GaussianFormer's start_level=1 with one
on_output extra conv for the occupancy presets and their pre-training, SparseBEV's max-pooled fifth level for
R101, and every pipeline's fine-tuning reading the FPN its pre-training trained."""

from pathlib import Path

import pytest
import torch

from sqs.model.backbone import ARCHITECTURES
from sqs.model.detector_config import PRESETS as DETECTOR_PRESETS
from sqs.model.fpn import FPN
from sqs.pipeline.graph import load
from sqs.train.finetune_detection_config import PRESETS as DETECTION_PRESETS
from sqs.train.finetune_occupancy_config import PRESETS as OCCUPANCY_PRESETS
from sqs.train.modes import loads_backbone
from sqs.train.pretrain_config import PRESETS as PRETRAIN_PRESETS

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def identity_fpn(strides, extra="conv", d: int = 2) -> FPN:
    """An FPN on d-channel C2..C5 whose every conv passes its input through (1x1 and 3x3 centre taps = identity,
    zero biases), so each output is what the wiring alone makes of the inputs."""
    fpn = FPN((d,) * 4, d, strides, extra)
    with torch.no_grad():
        for conv in fpn.modules():
            if isinstance(conv, torch.nn.Conv2d):
                conv.weight.zero_()
                conv.bias.zero_()
                k = conv.kernel_size[0] // 2
                conv.weight[:, :, k, k] = torch.eye(d)
    return fpn


def backbone_levels(h: int, w: int, d: int = 2, c5: float = -1.0) -> list[torch.Tensor]:
    """C2..C5 of an h x w image (strides 4-32, sizes rounded up); C5 filled with `c5`, the rest zero."""
    sizes = [(-(-h // s), -(-w // s)) for s in (4, 8, 16, 32)]
    levels = [torch.zeros(1, d, *hw) for hw in sizes]
    levels[-1].fill_(c5)
    return levels


def test_the_first_on_output_extra_conv_reads_p5_unrectified_and_the_next_its_relu():
    """mmdet: P6 = conv(P5), P7 = conv(relu(P6)). With identity convs and P5 = -1 everywhere, P6 is -1 on its
    6 x 7 grid (a ReLU before it would make it 0) and P7 = relu(-1) sampled = 0."""
    fpn = identity_fpn((8, 16, 32, 64, 128))
    p3, p4, p5, p6, p7 = fpn(backbone_levels(352, 416))
    assert p5.shape[-2:] == (11, 13) and torch.equal(p5, torch.full_like(p5, -1.0))
    assert p6.shape[-2:] == (6, 7) and torch.equal(p6, torch.full_like(p6, -1.0))
    assert p7.shape[-2:] == (3, 4) and torch.equal(p7, torch.zeros_like(p7))
    assert torch.equal(p4, torch.full_like(p4, -1.0))  # top-down: P4 = lateral(C4) + upsampled P5


def test_a_pooled_extra_level_is_every_other_pixel_of_p5_and_has_no_weights():
    torch.manual_seed(0)
    pooled, plain = FPN((8, 16, 32, 64), 4, (4, 8, 16, 32, 64), "pool"), FPN((8, 16, 32, 64), 4, (4, 8, 16, 32))
    assert {k: v.shape for k, v in pooled.state_dict().items()} == {k: v.shape for k, v in plain.state_dict().items()}
    levels = [torch.randn(1, c, h, w) for c, (h, w) in zip((8, 16, 32, 64), ((16, 24), (8, 12), (4, 6), (2, 3)))]
    outs = pooled(levels)
    p5, p6 = outs[3], outs[4]
    assert p5.shape[-2:] == (2, 3) and p6.shape[-2:] == (1, 2)
    assert torch.equal(p6, p5[..., ::2, ::2])
    big = pooled([torch.randn(1, c, 7, 9) for c in (8, 16, 32, 64)])[4]  # odd sizes round up, as the conv's do
    assert big.shape[-2:] == (4, 5)


def test_extra_level_modes_are_checked():
    with pytest.raises(ValueError, match="extra levels"):
        FPN((2,) * 4, 2, (8, 16, 32, 64), "max")


def out_channels(depth: int) -> tuple[int, ...]:
    kind, _ = ARCHITECTURES[depth]
    return tuple(64 * 2**i * (1 if kind == "basic" else 4) for i in range(4))


def level_sizes(cfg_strides, extra, image_hw) -> list[tuple[int, int]]:
    """The FPN's level sizes for an image, from a 1-channel FPN on zero C2..C5 of that image's sizes."""
    fpn = FPN((1,) * 4, 1, cfg_strides, extra)
    with torch.no_grad():
        return [tuple(o.shape[-2:]) for o in fpn(backbone_levels(*image_hw, d=1, c5=0.0))]


# (name, strides, extra, image size (H, W), the level sizes upstream reports or mmdet's arithmetic gives)
PRESET_LEVELS = [
    # GaussianFormer's 864 x 1600: 108x200, 54x100, 27x50, 14x25 (docs/reference-model.md §2.1)
    ("occupancy paper", OCCUPANCY_PRESETS["paper"].model, "conv", (864, 1600),
     [(108, 200), (54, 100), (27, 50), (14, 25)]),
    ("occupancy paper_gs144000", OCCUPANCY_PRESETS["paper_gs144000"].model, "conv", (864, 1600),
     [(108, 200), (54, 100), (27, 50), (14, 25)]),
    ("pretrain paper", PRETRAIN_PRESETS["paper"].model, "conv", (864, 1600),
     [(108, 200), (54, 100), (27, 50), (14, 25)]),
    # SparseBEV R50 704 x 256: strides 4-32
    ("detection paper", DETECTION_PRESETS["paper"].model, None, (256, 704), [(64, 176), (32, 88), (16, 44), (8, 22)]),
    # SparseBEV R101 1408 x 512: strides 4-64, the fifth max-pooled
    ("detection r101", DETECTION_PRESETS["r101_1408x512"].model, None, (512, 1408),
     [(128, 352), (64, 176), (32, 88), (16, 44), (8, 22)]),
]  # fmt: skip


@pytest.mark.parametrize(("name", "model", "extra", "image_hw", "sizes"), PRESET_LEVELS,
                         ids=[p[0] for p in PRESET_LEVELS])  # fmt: skip
def test_preset_strides_and_level_sizes(name, model, extra, image_hw, sizes):
    extra = extra or model.fpn_extra
    assert level_sizes(model.fpn_strides, extra, image_hw) == sizes
    expected_strides = (8, 16, 32, 64) if name.startswith(("occupancy", "pretrain")) else (4, 8, 16, 32)
    assert tuple(model.fpn_strides[:4]) == expected_strides
    assert DETECTOR_PRESETS["paper_r101"].fpn_extra == "pool" and DETECTOR_PRESETS["paper"].fpn_extra == "conv"


def _fpn_layout(model) -> dict:
    """Parameter names and shapes of the FPN a model configuration (ModelConfig or DetectorConfig) builds."""
    fpn = FPN(out_channels(model["depth"]), model["embed_dims"], model["fpn_strides"], model.get("fpn_extra", "conv"))
    return {k: tuple(v.shape) for k, v in fpn.state_dict().items()}


def _upstream(graph, node, kind: str):
    todo, seen = list(node.inputs.values()), set()
    while todo:
        up = graph.nodes[todo.pop()]
        if up.kind == kind:
            return up
        if up.id not in seen:
            seen.add(up.id)
            todo.extend(up.inputs.values())
    return None


@pytest.mark.parametrize("path", sorted(PIPELINES.glob("*.toml")), ids=lambda p: p.name)
def test_every_fine_tuning_that_loads_the_backbone_gets_its_pre_trainings_fpn(path):
    """Occupancy loads the FPN strictly; detection loads it where the width agrees, and skips it silently
    otherwise, so wherever the widths agree the two FPNs must be the same layout."""
    graph = load(path)
    checked = 0
    for node in graph.nodes.values():
        if node.kind not in ("finetune_occupancy", "finetune_detection"):
            continue
        mode = node.params["mode"] or node.variant.get(node.stage, "scratch")
        pretrain = _upstream(graph, node, "pretrain")
        if not loads_backbone(mode) or pretrain is None:
            continue
        fine, pre = node.params["model"], pretrain.params["model"]
        if node.kind == "finetune_detection" and fine["embed_dims"] != pre["embed_dims"]:
            continue
        assert _fpn_layout(fine) == _fpn_layout(pre), (path.name, node.id, pretrain.id)
        checked += 1
    if path.name in ("demo.toml", "nuscenes-occupancy.toml", "nuscenes-detection.toml"):
        assert checked >= 1
