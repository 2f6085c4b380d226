"""Backbone (and FPN) weights in and out, with key maps written out and nothing dropped silently.

    report = load_backbone(resnet, "checkpoints/fcos3d_r101_dcn.pth", "mmdet", style="caffe",
                           dcn_stages=(False, False, True, True), ignore=("neck.*", "bbox_head.*"))
    report = load_backbone(resnet, "checkpoints/r101_dcn_fcos3d_pretrain.pth", "mmdet", style="caffe",
                           dcn_stages=(False, False, True, True), ignore=("img_neck.*",), key_prefix="img_")
    print(describe_keys(read_state_dict("some.pth", "weights-info")[0]))  # `sqs weights-info FILE`
    save_mmdet(encoder.backbone, encoder.fpn, "sqs_r101_dcn.pth", meta={...})   # sqs/infer/export_weights.py

Formats (the file is read with `torch.load(weights_only=True)`; an mmengine checkpoint's `state_dict` is unwrapped):
    mmdet        mmdetection / mmdetection3d detectors: the ResNet under `backbone.` with torchvision's names
                 (`mmdet/models/backbones/resnet.py`, `deep_stem=False`, `avg_down=False`), DCNv2 offset branches
                 at `backbone.layerI.J.conv2.conv_offset.{weight,bias}`, the FPN under `neck.` as mmcv ConvModules
                 (`neck.lateral_convs.L.conv.{weight,bias}`, `neck.fpn_convs.L.conv.*`, extra convs continuing the
                 fpn_convs numbering), anything else (`bbox_head.*`, `rpn_head.*`, ...) the detector's.
    torchvision  a torchvision ResNet state dict: our names exactly, `fc.*` its ImageNet classifier.
    sqs          this project's state dicts (a pre-training's model.pt, an export's backbone.pt): `backbone.*`
                 and `fpn.*` with sqs/model/backbone.py's and sqs/model/fpn.py's names.

Rules of `load_backbone`: every checkpoint key either maps onto a parameter or buffer of the network, or is
declared in `ignore` (fnmatch patterns on the checkpoint's own key names); every network key is matched; every
`ignore` pattern matches at least one key (a pattern that matches nothing means the file is not the one
declared). BatchNorm's `num_batches_tracked` counters are not weights: a FrozenBatchNorm2d has none to receive
them and a BatchNorm2d keeps its own when the file has none. The style and DCN layout the configuration declares
for the file are checked against the network's and against the file's offset keys, each mismatch an error that
names the keys. Errors name `where` (the config field) and the file.

Legacy DCN keys: files written before mmcv's ModulatedDeformConv2dPack took version 2 hold a block's offset
branch beside its convolution, `layerI.J.conv2_offset.{weight,bias}`; mmcv (`mmcv/ops/modulated_deform_conv.py`,
`_load_from_state_dict`) renames them on load to `layerI.J.conv2.conv_offset.*`, and so does `load_backbone`
(LoadReport.renamed lists them).
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from sqs.model.backbone import FrozenBatchNorm2d, ResNet
from sqs.model.fpn import BACKBONE_STRIDES, FPN

FORMATS = ("mmdet", "torchvision", "sqs")
BACKBONE_PREFIX = {"mmdet": "backbone.", "torchvision": "", "sqs": "backbone."}
NECK_PREFIX = {"mmdet": "neck.", "sqs": "fpn."}
COUNTER = "num_batches_tracked"


class BackboneWeightsError(ValueError):
    """A checkpoint that does not fit the network or its declaration; the message names the keys."""


@dataclass
class LoadReport:
    """What `load_backbone` did: network keys loaded, checkpoint keys ignored (as declared), counters skipped."""

    loaded: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    counters_skipped: list[str] = field(default_factory=list)
    renamed: list[str] = field(default_factory=list)  # legacy `conv2_offset.*` keys, by their names in the file


LEGACY_OFFSET = re.compile(r"^(.*\.conv2)_offset\.(weight|bias)$")


def rename_legacy_offsets(state: dict[str, Tensor], where: str) -> tuple[dict[str, Tensor], list[str]]:
    """(state with every legacy `X.conv2_offset.P` key as `X.conv2.conv_offset.P`, the renamed keys): the rename
    mmcv applies to a DCNv2 state dict older than version 2. A file holding both names of one key is an error."""
    out, renamed = {}, []
    for key, value in state.items():
        match = LEGACY_OFFSET.match(key)
        new = f"{match[1]}.conv_offset.{match[2]}" if match else key
        if match and new in state:
            raise BackboneWeightsError(f"{where}: holds both {key} (mmcv's legacy name) and {new}")
        out[new] = value
        if match:
            renamed.append(key)
    return out, renamed


def describe_keys(state: Mapping[str, Tensor]) -> str:
    """What a state dict holds, for `sqs weights-info`: per top-level prefix its key count and parameter count,
    the layout it looks like (`img_backbone.*`: key_prefix "img_"), and its DCN offset keys (legacy or not)."""
    groups: dict[str, list[int]] = {}
    for key, value in state.items():
        group = groups.setdefault(key.split(".", 1)[0], [0, 0])
        group[0] += 1
        group[1] += value.numel()
    lines = [f"{name}.*  {keys} keys, {numel:,} values" for name, (keys, numel) in groups.items()]
    prefix = "img_" if "img_backbone" in groups else ""
    if prefix or "backbone" in groups:
        lines.append(f"layout: mmdet with backbone_key_prefix {prefix!r} (the other prefixes are for "
                     "backbone_weights_ignore)")
    legacy = [k for k in state if LEGACY_OFFSET.match(k)]
    offsets = _stages_with_offsets(rename_legacy_offsets(dict(state), "weights-info")[0], f"{prefix}backbone.")
    lines.append(f"DCN offsets per stage (layer1..4): {list(offsets)}" + (f"; {len(legacy)} legacy conv2_offset.* "
                 "keys, renamed on load" if legacy else ""))  # fmt: skip
    return "\n".join(lines)


def _listing(keys: Sequence[str], limit: int = 8) -> str:
    keys = list(keys)
    more = f" ... and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def read_state_dict(path: str, where: str) -> tuple[dict[str, Tensor], dict]:
    """(state dict, meta) of a checkpoint file, loaded with weights_only=True."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is the file's fault
        raise BackboneWeightsError(f"{where} {path}: cannot load with weights_only=True ({e}); save the state "
                                   "dict alone with torch.save") from e  # fmt: skip
    if not isinstance(obj, Mapping):
        raise BackboneWeightsError(f"{where} {path}: expected a state dict or a checkpoint dict, got {type(obj)}")
    state = obj.get("state_dict", obj)
    meta = obj.get("meta", {}) if "state_dict" in obj else {}
    tensors = {k: v for k, v in state.items() if isinstance(v, Tensor)}
    if not tensors:
        raise BackboneWeightsError(f"{where} {path}: holds no tensors")
    return tensors, meta if isinstance(meta, Mapping) else {}


def fpn_key_map(fpn: FPN, prefix: str = "neck.") -> dict[str, str]:
    """FPN parameter name -> mmdet's name (mmdet/models/necks/fpn.py: ConvModules, so `.conv.` inside; the extra
    convs continue fpn_convs' numbering after the backbone levels)."""
    names = {}
    n = len(fpn.fpn_convs)
    for part in ("weight", "bias"):
        for i in range(len(fpn.lateral_convs)):
            names[f"lateral_convs.{i}.{part}"] = f"{prefix}lateral_convs.{i}.conv.{part}"
            names[f"fpn_convs.{i}.{part}"] = f"{prefix}fpn_convs.{i}.conv.{part}"
        for j in range(len(fpn.extra_convs)):
            names[f"extra_convs.{j}.{part}"] = f"{prefix}fpn_convs.{n + j}.conv.{part}"
    return names


def _stages_with_offsets(keys, prefix: str) -> tuple[bool, ...]:
    return tuple(any(k.startswith(f"{prefix}layer{s}.") and ".conv_offset." in k for k in keys) for s in range(1, 5))


def _offset_keys(keys, prefix: str, stages) -> list[str]:
    return [k for k in keys if ".conv_offset." in k and any(k.startswith(f"{prefix}layer{s + 1}.")
                                                            for s in stages)]  # fmt: skip


def _stride_keys(prefix: str, depth: int) -> list[str]:
    # The convolutions whose stride the style moves: the first bottleneck of layer2..4.
    if depth < 50:
        return []
    return [f"{prefix}layer{s}.0.{c}.weight" for s in (2, 3, 4) for c in ("conv1", "conv2")]


def check_layout(backbone: ResNet, keys, prefix: str, style: str, dcn_stages: Sequence[bool], where: str) -> None:
    """The file's declared style and DCN layout against the network's and the file's offset keys."""
    dcn_stages = tuple(bool(d) for d in dcn_stages)
    if style != backbone.style and backbone.depth >= 50:
        raise BackboneWeightsError(
            f"{where}: the checkpoint is declared {style!r} style but the network is {backbone.style!r}: the "
            f"stride of {_listing(_stride_keys(prefix, backbone.depth))} would sit on the wrong convolution; set "
            f"the model's backbone_style to {style!r} (or declare the checkpoint's style correctly)")
    found = _stages_with_offsets(keys, prefix)
    if found != dcn_stages:
        extra = [s for s in range(4) if found[s] and not dcn_stages[s]]
        missing = [s for s in range(4) if dcn_stages[s] and not found[s]]
        detail = (f"offset keys the declaration does not have: {_listing(_offset_keys(keys, prefix, extra))}"
                  if extra else f"no {prefix}layer{missing[0] + 1}.*.conv2.conv_offset.* keys")
        raise BackboneWeightsError(f"{where}: the checkpoint's DCN layout {found} is not the declared "
                                   f"backbone_weights_dcn {dcn_stages} ({detail})")  # fmt: skip
    if dcn_stages != backbone.dcn_stages:
        extra = [s for s in range(4) if dcn_stages[s] and not backbone.dcn_stages[s]]
        if extra:
            detail = (f"the network has no DCN for {_listing(_offset_keys(keys, prefix, extra))}; loading would "
                      "drop the learnt offsets and sample a regular grid")
        else:
            missing = [f"layer{s + 1}.*.conv2.conv_offset.weight" for s in range(4)
                       if backbone.dcn_stages[s] and not dcn_stages[s]]  # fmt: skip
            detail = f"the checkpoint has no offsets for the network's {_listing(missing)}"
        raise BackboneWeightsError(f"{where}: the checkpoint's DCN layout {dcn_stages} is not the network's "
                                   f"dcn_stages {backbone.dcn_stages}: {detail}")  # fmt: skip


def _frozen_bn_prefixes(module: nn.Module) -> set[str]:
    return {name + "." if name else "" for name, m in module.named_modules() if isinstance(m, FrozenBatchNorm2d)}


def load_backbone(backbone: ResNet, path: str, format: str, *, style: str, dcn_stages: Sequence[bool],
                  ignore: Sequence[str] = (), fpn: FPN | None = None, where: str = "backbone_weights",
                  key_prefix: str = "") -> LoadReport:
    """Load a checkpoint file into `backbone` (and `fpn`, when given and the format has one) by the module
    docstring's rules. style / dcn_stages: what the configuration declares the file to be; key_prefix: put before
    the format's prefixes ("img_" for GaussianFormer's and SparseBEV's `img_backbone.` / `img_neck.`). Returns a
    LoadReport; raises BackboneWeightsError naming every unmatched key otherwise."""
    if format not in FORMATS:
        raise BackboneWeightsError(f"{where}: format must be one of {FORMATS}, got {format!r}")
    where = f"{where} {path} ({format})"
    state, renamed = rename_legacy_offsets(read_state_dict(path, where)[0], where)
    prefix = key_prefix + BACKBONE_PREFIX[format]
    check_layout(backbone, state, prefix, style, dcn_stages, where)

    own_shapes = {id(backbone): {k: v.shape for k, v in backbone.state_dict().items()}}
    targets: dict[str, tuple[nn.Module, str]] = {prefix + k: (backbone, k) for k in own_shapes[id(backbone)]}
    if fpn is not None:
        own_shapes[id(fpn)] = {k: v.shape for k, v in fpn.state_dict().items()}
        if format not in NECK_PREFIX:
            raise BackboneWeightsError(f"{where}: a {format} checkpoint has no FPN to load")
        neck = key_prefix + NECK_PREFIX[format]
        names = fpn_key_map(fpn, neck) if format == "mmdet" else {k: neck + k for k in fpn.state_dict()}
        targets.update({src: (fpn, own) for own, src in names.items()})
    frozen = {prefix + p for p in _frozen_bn_prefixes(backbone)}

    report = LoadReport(renamed=renamed)
    unmatched_file, bad_shapes, values = [], [], {}
    for key, value in state.items():
        if key in targets:
            module, own = targets[key]
            expected = own_shapes[id(module)][own]
            if value.shape != expected:
                bad_shapes.append(f"{key} {tuple(value.shape)} vs the network's {tuple(expected)}")
            values[key] = value
        elif key.endswith("." + COUNTER) and key[: -len(COUNTER)] in frozen:
            report.counters_skipped.append(key)
        else:
            unmatched_file.append(key)
    unmatched_model = [k for k in targets if k not in state and not k.endswith("." + COUNTER)]
    ignored = [k for k in unmatched_file if any(fnmatch.fnmatchcase(k, p) for p in ignore)]
    undeclared = [k for k in unmatched_file if k not in set(ignored)]
    unused = [p for p in ignore if not any(fnmatch.fnmatchcase(k, p) for k in unmatched_file)]
    problems = []
    if bad_shapes:
        problems.append(f"shapes differ: {_listing(bad_shapes)}")
    if unmatched_model:
        problems.append(f"network keys the checkpoint lacks: {_listing(unmatched_model)}")
    if undeclared:
        problems.append(f"checkpoint keys that match nothing and are not declared ignored: {_listing(undeclared)}")
    if unused:
        problems.append(f"declared ignore patterns that match no unmatched key: {_listing(unused)}")
    if problems:
        raise BackboneWeightsError(f"{where}: " + "; ".join(problems))
    for module in {id(m): m for m, _ in targets.values()}.values():
        own_state = {own: values[src] for src, (m, own) in targets.items() if m is module and src in values}
        missing, unexpected = module.load_state_dict(own_state, strict=False)
        assert not unexpected and all(k.endswith(COUNTER) for k in missing), (missing, unexpected)
    report.loaded, report.ignored = sorted(values), ignored
    return report


def neck_meta(fpn: FPN, in_channels: Sequence[int]) -> dict:
    """mmdet's FPN arguments that build this FPN (mmdet/models/necks/fpn.py)."""
    convs = len(fpn.extra_convs)  # 0 for an FPN that max-pools its extra levels, or has none
    return {"type": "FPN", "in_channels": list(in_channels), "out_channels": fpn.fpn_convs[0].out_channels,
            "start_level": fpn.first, "num_outs": len(fpn.strides),
            "add_extra_convs": "on_output" if convs else False, "relu_before_extra_convs": bool(convs),
            "strides": list(fpn.strides)}  # fmt: skip


def backbone_meta(backbone: ResNet, norm: str) -> dict:
    """mmdet's ResNet arguments that build this backbone (mmdet/models/backbones/resnet.py)."""
    dcn = {"type": "DCNv2", "deform_groups": _deform_groups(backbone), "fallback_on_stride": False}
    return {"type": "ResNet", "depth": backbone.depth, "num_stages": 4, "out_indices": [0, 1, 2, 3],
            "style": backbone.style, "frozen_stages": backbone.frozen_stages or -1,
            "norm_cfg": {"type": "BN", "requires_grad": norm != "frozen"}, "norm_eval": norm != "batch",
            "dcn": dcn if any(backbone.dcn_stages) else None, "stage_with_dcn": list(backbone.dcn_stages)}  # fmt: skip


def _deform_groups(backbone: ResNet) -> int:
    from sqs.model.deform_conv import ModulatedDeformConv2dPack

    return next((m.deform_groups for m in backbone.modules() if isinstance(m, ModulatedDeformConv2dPack)), 1)


def mmdet_state_dict(backbone: ResNet, fpn: FPN, key_prefix: str = "") -> dict[str, Tensor]:
    """`backbone.*` (with a zero `num_batches_tracked` per frozen BatchNorm, which mmdet's BatchNorm expects)
    and `neck.*` under mmdet's names, each after `key_prefix`."""
    state = {}
    frozen = _frozen_bn_prefixes(backbone)
    for key, value in backbone.state_dict().items():
        state[f"{key_prefix}backbone.{key}"] = value.detach().clone()
        owner = key.rsplit(".", 1)[0] + "."
        if owner in frozen and key.endswith(".running_var"):
            state[f"{key_prefix}backbone.{owner}{COUNTER}"] = torch.zeros((), dtype=torch.long)
    names = fpn_key_map(fpn, key_prefix + "neck.")
    for key, value in fpn.state_dict().items():
        state[names[key]] = value.detach().clone()
    return state


def save_mmdet(backbone: ResNet, fpn: FPN, path, meta: dict, norm: str = "frozen", key_prefix: str = "") -> dict:
    """Write {"meta": ..., "state_dict": backbone.* + neck.*} (after `key_prefix`) with torch.save; meta gains the
    mmdet `backbone` and `neck` arguments. Returns the meta written. in_channels of the neck are the backbone's
    C2..C5."""
    in_channels = list(backbone.out_channels)
    meta = {**meta, "backbone": backbone_meta(backbone, norm), "neck": neck_meta(fpn, in_channels),
            "backbone_strides": list(BACKBONE_STRIDES), "key_prefix": key_prefix}  # fmt: skip
    torch.save({"meta": meta, "state_dict": mmdet_state_dict(backbone, fpn, key_prefix)}, path)
    return meta


def load_initial_weights(backbone: ResNet, cfg, where: str) -> LoadReport | None:
    """The recipe's (sqs/train/recipe.py) starting weights into `backbone`: None for random init, else the
    LoadReport of `load_backbone` with the file's declaration from `cfg` (where = the config table)."""
    path = cfg.initial_weights()
    if path is None:
        return None
    return load_backbone(backbone, path, **cfg.weight_declaration(), where=f"{where}.backbone_weights")
