"""The GaussianFormer-style occupancy model, with SQS's query interaction as a plug-in.

    images -> ResNet + FPN -> K semantic Gaussian anchors -> decoder layers [+ query interaction] -> Gaussians
           -> Gaussian-to-voxel splatting -> logits over the 200 x 200 x 16 SurroundOcc grid

The image encoder, anchors and decoder are the pre-training network itself (pretrainer.SQSPretrainer, the same
classes and the same construction), with a different anchor layout: each Gaussian carries 16 class scores
(softplus) instead of a colour, as GaussianFormer-25600's anchors do; or, without the head's empty Gaussian
(`empty_gaussian=False`, GaussianFormer-144000), 18 scores that include the empty class (NUM_DIRECT_SEMANTICS).
The occupancy model has its own anchors and decoder weights; what it can take from pre-training is
- the backbone + FPN weights (`load_backbone`, the `backbone` and `sqs` variants), and
- the frozen model's exported Gaussian queries (sqs/infer/export.py), which the query interaction
  (sqs/model/interaction.py) lets each task query read from its k nearest pre-trained Gaussians (the `queries`
  and `sqs` variants).
The head (gaussian_to_voxel.py) splats the last layer's Gaussians into voxel logits, channel c = SurroundOcc label c
(0 empty). GaussianFormer-25600 supervises only the last layer; `forward(..., all_layers=True)` splats every
layer's Gaussians too (`layer_logits`), for GaussianFormer-144000's loss on every layer
(sqs/train/occupancy_loss.py `occupancy_loss_over_layers`).

Where the interaction runs (`InteractionConfig.layers`, default: every decoder layer): inside each chosen layer,
after the sparse self-encoding and its norm and before the deformable attention, where the SQS fork's op list
puts its "interact" op. Every layer by default because the first layer's queries are still zero there: the
pre-trained features are the only content a task query has before it first looks at the images; each insertion
has its own weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from torch import Tensor, nn

from sqs.data.surroundocc import GRID, POINT_CLOUD_RANGE, VOXEL_SIZE
from sqs.model.gaussian_to_voxel import EMPTY_SCALAR_INIT, PAIRS_PER_CHUNK, GaussianToVoxel
from sqs.model.gaussians import Gaussians
from sqs.model.interaction import PretrainedQueries, QueryInteractions
from sqs.model.interaction_config import InteractionConfig
from sqs.model.pretrainer import SQSPretrainer
from sqs.model.pretrainer_config import PRESETS, ModelConfig

NUM_SEMANTIC_CLASSES = 16  # SurroundOcc's classes 1..16; channel 0 (empty) comes from the head's empty Gaussian
# Without the empty Gaussian (gs144000's semantic_dim 18): 0 empty, 1..16 the classes, 17 GaussianFormer's noise
# channel (never a target; sqs/model/gaussian_to_voxel.py)
NUM_DIRECT_SEMANTICS = 18


@dataclass(frozen=True)
class OccupancyConfig:
    """net: the Gaussian network (a pretrainer.ModelConfig; its colour fields and num_semantics are ignored:
    occupancy Gaussians carry the semantics `empty_gaussian` implies instead); interaction: the plug-in (one module
    per chosen decoder layer); empty_scalar_init: the splatting's empty-Gaussian weight (10); pairs_per_chunk: the
    splatting's memory bound; empty_gaussian: the head's learnt empty Gaussian (GaussianFormer's `with_empty`:
    gs25600 True, gs144000 False). The grid is SurroundOcc's, fixed."""

    net: ModelConfig = field(default_factory=lambda: replace(PRESETS["paper"], num_layers=4))
    interaction: InteractionConfig = InteractionConfig()
    empty_scalar_init: float = EMPTY_SCALAR_INIT
    pairs_per_chunk: int = PAIRS_PER_CHUNK
    empty_gaussian: bool = True

    @property
    def gaussian_net(self) -> ModelConfig:
        """`net` with the occupancy layout: no colour, 16 class scores (18 without the empty Gaussian)."""
        semantics = NUM_SEMANTIC_CLASSES if self.empty_gaussian else NUM_DIRECT_SEMANTICS
        return replace(self.net, has_color=False, num_semantics=semantics)


# "paper": GaussianFormer-25600 (4 decoder layers, 25,600 Gaussians of 0.08-0.64 m, D = 128) on the paper's
# image encoder (ResNet-101, FPN strides 8-64), so the paper preset's pre-trained backbone loads as it is;
# "demo": the demo pre-training network's encoder and decoder sizes.
OCCUPANCY_PRESETS: dict[str, OccupancyConfig] = {
    "paper": OccupancyConfig(),
    "demo": OccupancyConfig(net=PRESETS["demo"], interaction=InteractionConfig(gaussian_dims=64, param_dims=14)),
}


@dataclass
class OccupancyOutput:
    """logits (B, X, Y, Z, C) raw head sums of the last layer, channel c = label c (C = 17, or 18 without the empty
    Gaussian); gaussians: the last layer's (with semantics); layer_logits: every layer's logits, first to last (the
    last is `logits`), when the forward was asked for all layers, else None."""

    logits: Tensor
    gaussians: Gaussians
    layer_logits: list[Tensor] | None = None


class OccupancyModel(nn.Module):
    """forward(images (B, N, H, W, 3) uint8 or [0, 1] RGB, intrinsics (B, N, 3, 3), cam2lidar (B, N, 4, 4),
    pretrained: PretrainedQueries or None, all_layers: splat every decoder layer, not only the last) ->
    OccupancyOutput. `pretrained` is required when the interaction is enabled and ignored otherwise. The
    prediction is `logits.argmax(-1)`, in SurroundOcc labels (18 channels: 17, the noise channel, is a miss)."""

    def __init__(self, cfg: OccupancyConfig):
        super().__init__()
        self.cfg = cfg
        net = cfg.gaussian_net
        self.net = SQSPretrainer(net)
        self.interactions = QueryInteractions(cfg.interaction, net.embed_dims, net.num_layers)
        self.placement = self.interactions.placement
        self.head = GaussianToVoxel(POINT_CLOUD_RANGE[:3], VOXEL_SIZE, GRID, cfg.empty_scalar_init, cfg.pairs_per_chunk,
                                    cfg.empty_gaussian)  # fmt: skip

    @property
    def backbone(self) -> nn.Module:
        """The image backbone (what sqs.train.optim.build_optimizer gives its own learning-rate multiplier)."""
        return self.net.backbone

    def load_backbone(self, state: dict[str, Tensor], source: str = "the checkpoint") -> None:
        """Load backbone + FPN weights from a state dict with `backbone.*` / `fpn.*` keys (a pre-trained
        SQSPretrainer's, or export's backbone.pt); both must fit (sqs/model/image_encoder.py)."""
        self.net.load_encoder(state, source)

    def forward(self, images: Tensor, intrinsics: Tensor, cam2lidar: Tensor,
                pretrained: PretrainedQueries | None = None, all_layers: bool = False) -> OccupancyOutput:  # fmt: skip
        interactions = None
        if self.placement:
            if pretrained is None:
                raise ValueError("OccupancyModel: the query interaction is enabled, so `pretrained` (the exported "
                                 "Gaussian queries of these samples) is required")  # fmt: skip
            pretrained = pretrained.to(images.device, self.net.anchors.anchor.dtype)  # exported features are float16
            interactions = []
            for i in range(self.cfg.gaussian_net.num_layers):
                at = self.interactions.at(i, pretrained)
                interactions.append(None if at is None else lambda q, g, at=at: at(q, g.means))
        out = self.net(images, intrinsics, cam2lidar, interactions)
        if not all_layers:
            return OccupancyOutput(logits=self.head(out.gaussians), gaussians=out.gaussians)
        layer_logits = [self.head(g) for g in out.layers]
        return OccupancyOutput(logits=layer_logits[-1], gaussians=out.gaussians, layer_logits=layer_logits)
