"""Checkpoints that cannot load wrong (sqs/model/backbone_weights.py): an FCOS3D R101-DCN state dict with
mmdet's key names, the errors for the wrong network or file, the caffe bottleneck, export-weights' round trip."""

import json

import pytest
import torch
import torch.nn.functional as F

from sqs.cli import main
from sqs.model.backbone import FCOS3D_DCN, NO_DCN, ResNet
from sqs.model.backbone_weights import BackboneWeightsError, load_backbone, load_initial_weights
from sqs.model.deform_conv import ModulatedDeformConv2dPack
from sqs.model.image_encoder import ImageEncoder

BLOCKS_101 = (3, 4, 23, 3)
BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
FCOS3D = dict(style="caffe", dcn_stages=FCOS3D_DCN, ignore=("neck.*", "bbox_head.*"))


def fcos3d_state_dict() -> dict:
    """mmdetection3d's FCOS3D R101-DCN checkpoint keys (`fcos3d_r101_caffe_fpn_gn-head_dcn_2x8_1x_nus-mono3d`),
    written from mmdet's naming rules, not from our model: ResNet under backbone. with DCNv2 offsets in layer3/4,
    the 256-wide FPN (start_level 1, 2 extra convs) under neck., the mono-3D head under bbox_head. Random values."""
    g = torch.Generator().manual_seed(0)
    shapes = {"backbone.conv1.weight": (64, 3, 7, 7), **{f"backbone.bn1.{k}": (64,) for k in BN}}
    inplanes = 64
    for s, blocks in enumerate(BLOCKS_101, start=1):
        planes = 64 * 2 ** (s - 1)
        for i in range(blocks):
            p = f"backbone.layer{s}.{i}"
            shapes[f"{p}.conv1.weight"] = (planes, inplanes, 1, 1)
            shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            if s >= 3:
                shapes[f"{p}.conv2.conv_offset.weight"] = (27, planes, 3, 3)
                shapes[f"{p}.conv2.conv_offset.bias"] = (27,)
            shapes[f"{p}.conv3.weight"] = (4 * planes, planes, 1, 1)
            for j, c in ((1, planes), (2, planes), (3, 4 * planes)):
                shapes.update({f"{p}.bn{j}.{k}": (c,) for k in BN})
            if i == 0:
                shapes[f"{p}.downsample.0.weight"] = (4 * planes, inplanes, 1, 1)
                shapes.update({f"{p}.downsample.1.{k}": (4 * planes,) for k in BN})
            inplanes = 4 * planes
    for lvl, c in enumerate((512, 1024, 2048)):
        shapes[f"neck.lateral_convs.{lvl}.conv.weight"], shapes[f"neck.lateral_convs.{lvl}.conv.bias"] = (256, c, 1, 1), (256,)
    for lvl in range(5):
        shapes[f"neck.fpn_convs.{lvl}.conv.weight"], shapes[f"neck.fpn_convs.{lvl}.conv.bias"] = (256, 256, 3, 3), (256,)
    for branch in ("cls_convs", "reg_convs"):
        for i in range(2):
            shapes[f"bbox_head.{branch}.{i}.conv.weight"] = (256, 256, 3, 3)
            shapes[f"bbox_head.{branch}.{i}.gn.weight"] = shapes[f"bbox_head.{branch}.{i}.gn.bias"] = (256,)
    shapes["bbox_head.cls_convs.1.conv.conv_offset.weight"] = (27, 256, 3, 3)  # dcn_on_last_conv: not the backbone's
    shapes["bbox_head.cls_convs.1.conv.conv_offset.bias"] = (27,)
    shapes.update({"bbox_head.conv_cls.weight": (10, 256, 1, 1), "bbox_head.conv_cls.bias": (10,),
                   "bbox_head.conv_centerness.weight": (1, 256, 1, 1), "bbox_head.conv_centerness.bias": (1,),
                   "bbox_head.conv_dir_cls.weight": (2, 256, 1, 1), "bbox_head.conv_attr.weight": (9, 256, 1, 1),
                   **{f"bbox_head.scales.{i}.{j}.scale": () for i in range(5) for j in range(3)}})  # fmt: skip
    state = {}
    for k, shape in shapes.items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(1000)
        elif k.endswith("running_var"):
            state[k] = torch.rand(shape, generator=g) + 0.5
        else:
            state[k] = torch.randn(shape, generator=g) * 0.05
    return state


@pytest.fixture(scope="module")
def fcos3d_file(tmp_path_factory):
    state = fcos3d_state_dict()
    path = tmp_path_factory.mktemp("ckpt") / "r101_dcn_fcos3d_pretrain.pth"
    torch.save({"meta": {"mmdet_version": "2.x"}, "state_dict": state}, path)
    return str(path), state


def test_fcos3d_checkpoint_loads_into_the_caffe_r101_dcn(fcos3d_file):
    path, state = fcos3d_file
    net = ResNet(101, norm="frozen", frozen_stages=1, style="caffe", dcn_stages=FCOS3D_DCN)
    report = load_backbone(net, path, "mmdet", **FCOS3D)
    own = net.state_dict()
    assert sorted(report.loaded) == sorted("backbone." + k for k in own)  # every backbone key, none left over
    assert set(report.ignored) == {k for k in state if k.startswith(("neck.", "bbox_head."))}
    assert len(report.counters_skipped) == sum(k.endswith("num_batches_tracked") for k in state)
    for k, v in own.items():
        assert torch.equal(v, state["backbone." + k]), k
    assert isinstance(net.layer3[0].conv2, ModulatedDeformConv2dPack) and not hasattr(net.layer2[0].conv2, "conv_offset")
    assert net.layer2[0].conv1.stride == (2, 2)  # caffe: the stride is on the 1x1


def test_both_fcos3d_layouts_load_through_the_recipe_with_their_declared_ignores(fcos3d_file, tmp_path):
    # mmdetection3d's file (backbone.* / neck.* / bbox_head.*) with the presets' FCOS3D_WEIGHTS, and DETR3D's
    # conversion that GaussianFormer loads (img_backbone.* / img_neck.*, no head) with FCOS3D_DETR3D_WEIGHTS.
    from dataclasses import replace

    from sqs.train.finetune_occupancy_config import PRESETS
    from sqs.train.recipe import FCOS3D_DETR3D_WEIGHTS, FCOS3D_WEIGHTS

    path, state = fcos3d_file
    detr3d = {"img_" + k: v for k, v in state.items() if not k.startswith("bbox_head.")}
    torch.save({"state_dict": detr3d}, tmp_path / "detr3d.pth")
    net = ResNet(101, norm="frozen", frozen_stages=1, style="caffe", dcn_stages=FCOS3D_DCN)
    for file, decl, ignored in ((path, FCOS3D_WEIGHTS, ("neck.", "bbox_head.")),
                                (str(tmp_path / "detr3d.pth"), FCOS3D_DETR3D_WEIGHTS, ("img_neck.",))):
        cfg = replace(PRESETS["paper"], backbone_weights=file, **decl)
        report = load_initial_weights(net, cfg, "finetune_occupancy")
        prefix = decl["backbone_key_prefix"]
        assert sorted(report.loaded) == sorted(f"{prefix}backbone.{k}" for k in net.state_dict())
        assert report.ignored and all(k.startswith(ignored) for k in report.ignored) and not report.renamed
    assert torch.equal(net.layer3[1].conv2.conv_offset.weight, state["backbone.layer3.1.conv2.conv_offset.weight"])
    # The DETR3D file declared as mmdetection3d's: nothing under backbone.*, the keys named.
    cfg = replace(PRESETS["paper"], backbone_weights=str(tmp_path / "detr3d.pth"), **FCOS3D_WEIGHTS)
    with pytest.raises(BackboneWeightsError, match=r"no backbone\.layer3\.\*\.conv2\.conv_offset"):
        load_initial_weights(net, cfg, "finetune_occupancy")


def test_mmcv_legacy_offset_keys_are_renamed_on_load(fcos3d_file, tmp_path):
    # mmcv's ModulatedDeformConv2dPack before version 2: layer3.0.conv2_offset.weight for layer3.0.conv2.conv_offset.
    path, state = fcos3d_file
    legacy = {k.replace(".conv2.conv_offset.", ".conv2_offset."): v for k, v in state.items()}
    torch.save(legacy, tmp_path / "legacy.pth")
    net = ResNet(101, norm="frozen", frozen_stages=1, style="caffe", dcn_stages=FCOS3D_DCN)
    report = load_backbone(net, str(tmp_path / "legacy.pth"), "mmdet", **FCOS3D)
    offsets = [k for k in state if k.startswith("backbone.") and ".conv2.conv_offset." in k]
    assert sorted(report.renamed) == sorted(k.replace(".conv2.conv_offset.", ".conv2_offset.") for k in offsets)
    assert len(offsets) == 2 * (23 + 3) and "bbox_head.cls_convs.1.conv.conv_offset.weight" in report.ignored
    assert torch.equal(net.layer4[2].conv2.conv_offset.bias, state["backbone.layer4.2.conv2.conv_offset.bias"])
    both = {**legacy, "backbone.layer3.0.conv2.conv_offset.weight": state["backbone.layer3.0.conv2.conv_offset.weight"]}
    torch.save(both, tmp_path / "both.pth")
    with pytest.raises(BackboneWeightsError, match=r"both backbone\.layer3\.0\.conv2_offset\.weight"):
        load_backbone(net, str(tmp_path / "both.pth"), "mmdet", **FCOS3D)


def test_weights_info_names_a_file_s_layout(fcos3d_file, tmp_path, capsys):
    _, state = fcos3d_file
    small = {"img_" + k.replace(".conv2.conv_offset.", ".conv2_offset."): v for k, v in state.items()
             if k.startswith(("backbone.layer4.", "neck.fpn_convs.0."))}  # fmt: skip
    torch.save(small, tmp_path / "small.pth")
    assert main(["weights-info", str(tmp_path / "small.pth"), "--keys"]) == 0
    out = capsys.readouterr().out
    assert f"{len(small)} tensors" in out and "img_neck.*  2 keys, 590,080 values" in out
    assert "backbone_key_prefix 'img_'" in out and "[False, False, False, True]; 6 legacy conv2_offset.*" in out
    assert "img_backbone.layer4.0.conv2_offset.weight (27, 512, 3, 3)" in out


@pytest.mark.parametrize(("net_args", "decl", "match"), [
    ({"style": "pytorch", "dcn_stages": FCOS3D_DCN}, FCOS3D,
     r"declared 'caffe' style but the network is 'pytorch'.*backbone\.layer2\.0\.conv1\.weight"),
    ({"style": "caffe", "dcn_stages": NO_DCN}, FCOS3D,
     r"not the network's dcn_stages.*no DCN for backbone\.layer3\.0\.conv2\.conv_offset\.weight"),
    ({"style": "caffe", "dcn_stages": FCOS3D_DCN}, {**FCOS3D, "dcn_stages": NO_DCN},
     r"DCN layout \(False, False, True, True\) is not the declared.*backbone\.layer3\.0\.conv2\.conv_offset"),
    ({"style": "caffe", "dcn_stages": FCOS3D_DCN}, {**FCOS3D, "ignore": ("neck.*",)},
     r"not declared ignored: bbox_head\."),
    ({"style": "caffe", "dcn_stages": FCOS3D_DCN}, {**FCOS3D, "ignore": ("neck.*", "bbox_head.*", "img_neck.*")},
     r"declared ignore patterns that match no unmatched key: img_neck\.\*"),
])  # fmt: skip
def test_the_fcos3d_dict_into_the_wrong_network_or_declaration_is_an_error(fcos3d_file, net_args, decl, match):
    path, _ = fcos3d_file
    with torch.device("meta"):
        net = ResNet(101, norm="frozen", **net_args)
    with pytest.raises(BackboneWeightsError, match=match):
        load_backbone(net, path, "mmdet", **decl, where="pretrain.backbone_weights")


def test_a_dict_without_offsets_into_a_dcn_network_names_the_missing_keys(tmp_path):
    state = {k: v for k, v in fcos3d_state_dict().items() if ".conv_offset." not in k or "bbox_head" in k}
    torch.save(state, tmp_path / "no_dcn.pth")
    with torch.device("meta"):
        net = ResNet(101, norm="frozen", style="caffe", dcn_stages=FCOS3D_DCN)
    with pytest.raises(BackboneWeightsError, match=r"no offsets for the network's layer3\.\*\.conv2\.conv_offset"):
        load_backbone(net, str(tmp_path / "no_dcn.pth"), "mmdet", **{**FCOS3D, "dcn_stages": NO_DCN})
    # Declared as DCN, the file's own layout gives it away.
    with pytest.raises(BackboneWeightsError, match=r"no backbone\.layer3\.\*\.conv2\.conv_offset\.\* keys"):
        load_backbone(net, str(tmp_path / "no_dcn.pth"), "mmdet", **FCOS3D)


class Evil:
    """Not a tensor: weights_only=True must refuse to rebuild it."""


def test_untrusted_pickles_are_refused(tmp_path):
    torch.save({"conv1.weight": torch.zeros(1), "x": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(BackboneWeightsError, match=r"evil\.pth.*weights_only=True"):
        load_backbone(ResNet(18), str(tmp_path / "evil.pth"), "torchvision", style="pytorch", dcn_stages=NO_DCN)


def reference_caffe_bottleneck(x, p, stride):
    """A caffe-style bottleneck written out by hand: the stride on the first 1x1, BatchNorm as eval-mode affine."""
    def bn(y, name):
        return F.batch_norm(y, p[f"{name}.running_mean"], p[f"{name}.running_var"], p[f"{name}.weight"],
                            p[f"{name}.bias"], training=False, eps=1e-5)  # fmt: skip
    out = F.relu(bn(F.conv2d(x, p["conv1.weight"], stride=stride), "bn1"))
    out = F.relu(bn(F.conv2d(out, p["conv2.weight"], padding=1), "bn2"))
    out = bn(F.conv2d(out, p["conv3.weight"]), "bn3")
    shortcut = bn(F.conv2d(x, p["downsample.0.weight"], stride=stride), "downsample.1")
    return F.relu(out + shortcut)


def test_caffe_bottleneck_equals_a_hand_written_reference():
    torch.manual_seed(0)
    net = ResNet(50, norm="frozen", style="caffe")
    block = net.layer2[0]
    with torch.no_grad():
        for name, buf in block.named_buffers():
            buf.copy_(torch.rand_like(buf) + 0.5 if "var" in name else torch.randn_like(buf) * 0.1)
    x = torch.randn(2, 256, 9, 11)
    params = {**dict(block.named_parameters()), **dict(block.named_buffers())}
    torch.testing.assert_close(block(x), reference_caffe_bottleneck(x, params, 2))
    # The pytorch style on the same weights differs (the stride moves to the 3x3), so the style matters.
    pytorch = ResNet(50, norm="frozen", style="pytorch").layer2[0]
    pytorch.load_state_dict(block.state_dict())
    assert pytorch(x).shape == block(x).shape and not torch.allclose(pytorch(x), block(x))


def test_dcn_resnet_runs_with_gradient_checkpointing():
    torch.manual_seed(0)
    plain = ResNet(50, style="caffe", dcn_stages=FCOS3D_DCN)
    with torch.no_grad():
        for m in plain.modules():
            if isinstance(m, ModulatedDeformConv2dPack):
                m.conv_offset.weight.normal_(0, 0.01)
    ckpt = ResNet(50, style="caffe", dcn_stages=FCOS3D_DCN, grad_checkpoint=True)
    ckpt.load_state_dict(plain.state_dict())
    plain.eval(), ckpt.eval()  # BatchNorm statistics fixed: the two passes see the same normalisation
    ckpt.grad_checkpoint = True
    x = torch.randn(1, 3, 64, 64, requires_grad=True)
    grads = []
    for model in (plain, ckpt):
        model.training = True  # checkpointing runs in training mode only; the BatchNorms stay in eval
        sum(o.square().mean() for o in model(x)).backward()
        grads.append(model.layer3[0].conv2.conv_offset.weight.grad)
    torch.testing.assert_close(grads[0], grads[1])
    assert grads[0].abs().sum() > 0


def test_export_weights_round_trip_through_the_cli(tmp_path):
    torch.manual_seed(0)
    model_cfg = {"depth": 50, "backbone_norm": "frozen", "frozen_stages": 1, "backbone_style": "caffe",
                 "dcn_stages": [False, False, True, True], "embed_dims": 32, "fpn_strides": [8, 16, 32, 64]}
    encoder = ImageEncoder(50, 32, (8, 16, 32, 64), "frozen", 1, "caffe", False, FCOS3D_DCN)
    state = {f"{part}.{k}": torch.randn_like(v) if v.is_floating_point() else v
             for part in ("backbone", "fpn") for k, v in getattr(encoder, part).state_dict().items()}
    state["anchors.means"] = torch.zeros(3)  # the rest of a pre-training's model.pt
    folder = tmp_path / "pretrain"
    folder.mkdir()
    torch.save(state, folder / "model.pt")
    (folder / "config.json").write_text(json.dumps({"pretrain": {"model": model_cfg, "input_size": [64, 64]}}))
    out = tmp_path / "sqs_r50_dcn.pth"
    assert main(["export-weights", str(folder), "--out", str(out)]) == 0

    ckpt = torch.load(out, weights_only=True)
    keys = set(ckpt["state_dict"])
    assert {"backbone.layer3.0.conv2.conv_offset.weight", "backbone.bn1.num_batches_tracked",
            "neck.lateral_convs.0.conv.weight", "neck.fpn_convs.3.conv.bias"} <= keys  # fmt: skip
    assert all(k.startswith(("backbone.", "neck.")) for k in keys)
    meta = ckpt["meta"]
    assert meta["backbone"]["style"] == "caffe" and meta["backbone"]["stage_with_dcn"] == [False, False, True, True]
    assert (meta["neck"]["start_level"], meta["neck"]["num_outs"], meta["neck"]["add_extra_convs"]) == (1, 4, "on_output")

    fresh = ImageEncoder(50, 32, (8, 16, 32, 64), "frozen", 1, "caffe", False, FCOS3D_DCN)
    report = load_backbone(fresh.backbone, str(out), "mmdet", style="caffe", dcn_stages=FCOS3D_DCN, fpn=fresh.fpn)
    assert report.ignored == []
    for part in ("backbone", "fpn"):
        for k, v in getattr(fresh, part).state_dict().items():
            assert torch.equal(v, state[f"{part}.{k}"]), (part, k)


def test_export_weights_with_gaussianformer_s_key_names(tmp_path):
    encoder = ImageEncoder(18, 16, (4, 8, 16, 32), "batch", 0)
    folder = tmp_path / "pretrain"
    folder.mkdir()
    torch.save({f"{part}.{k}": v for part in ("backbone", "fpn") for k, v in getattr(encoder, part).state_dict().items()},
               folder / "model.pt")
    model_cfg = {"depth": 18, "backbone_norm": "batch", "frozen_stages": 0, "embed_dims": 16}
    (folder / "config.json").write_text(json.dumps({"pretrain": {"model": model_cfg}}))
    out = tmp_path / "gf.pth"
    assert main(["export-weights", str(folder), "--out", str(out), "--key-prefix", "img_"]) == 0
    keys = set(torch.load(out, weights_only=True)["state_dict"])
    assert "img_backbone.layer1.0.conv1.weight" in keys and "img_neck.fpn_convs.3.conv.weight" in keys
    assert all(k.startswith(("img_backbone.", "img_neck.")) for k in keys)
    fresh = ImageEncoder(18, 16, (4, 8, 16, 32), "batch", 0)
    load_backbone(fresh.backbone, str(out), "mmdet", style="pytorch", dcn_stages=NO_DCN, fpn=fresh.fpn, key_prefix="img_")
    assert torch.equal(fresh.fpn.fpn_convs[3].weight, encoder.fpn.fpn_convs[3].weight)
