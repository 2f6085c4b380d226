"""The GaussianFormer-style occupancy model, with SQS's query interaction as a plug-in.

    images -> ResNet + FPN -> K semantic Gaussian anchors -> decoder layers [+ query interaction] -> Gaussians
           -> Gaussian-to-voxel splatting -> logits over the 200 x 200 x 16 SurroundOcc grid

The image encoder, anchors and decoder are the pre-training network itself (pretrainer.SQSPretrainer, the same
classes and the same construction), with a different anchor layout: each Gaussian carries 16 class scores
(softplus) instead of a colour, as GaussianFormer-25600's anchors do. The occupancy model has its own anchors
and decoder weights; what it can take from pre-training is
- the backbone + FPN weights (`load_backbone`, the `backbone` and `sqs` variants), and
- the frozen model's exported Gaussian queries (sqs/infer/export.py), which the query interaction
  (sqs/model/interaction.py) lets each task query read from its k nearest pre-trained Gaussians (the `queries`
  and `sqs` variants).
The head (gaussian_to_voxel.py) splats the last layer's Gaussians into voxel logits, channel c = SurroundOcc label c
(0 empty). Only the last layer is supervised, as in GaussianFormer-25600.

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


@dataclass(frozen=True)
class OccupancyConfig:
    """net: the Gaussian network (a pretrainer.ModelConfig; its colour fields are ignored: occupancy Gaussians
    carry semantics instead); interaction: the plug-in (one module per chosen decoder layer); empty_scalar_init:
    the splatting's empty-Gaussian weight (10); pairs_per_chunk: the splatting's memory bound. The grid is
    SurroundOcc's, fixed."""

    net: ModelConfig = field(default_factory=lambda: replace(PRESETS["paper"], num_layers=4))
    interaction: InteractionConfig = InteractionConfig()
    empty_scalar_init: float = EMPTY_SCALAR_INIT
    pairs_per_chunk: int = PAIRS_PER_CHUNK

    @property
    def gaussian_net(self) -> ModelConfig:
        """`net` with the occupancy layout: 16 class scores, no colour."""
        return replace(self.net, has_color=False, num_semantics=NUM_SEMANTIC_CLASSES)


# "paper": GaussianFormer-25600 (4 decoder layers, 25,600 Gaussians of 0.08-0.64 m, D = 128) on the paper's
# image encoder (ResNet-101, FPN strides 8-64), so the paper preset's pre-trained backbone loads as it is;
# "demo": the demo pre-training network's encoder and decoder sizes.
OCCUPANCY_PRESETS: dict[str, OccupancyConfig] = {
    "paper": OccupancyConfig(),
    "demo": OccupancyConfig(net=PRESETS["demo"], interaction=InteractionConfig(gaussian_dims=64, param_dims=14)),
}


@dataclass
class OccupancyOutput:
    """logits (B, X, Y, Z, 17) raw head sums, channel c = label c; gaussians: the last layer's (with semantics)."""

    logits: Tensor
    gaussians: Gaussians


class OccupancyModel(nn.Module):
    """forward(images (B, N, H, W, 3) uint8 or [0, 1] RGB, intrinsics (B, N, 3, 3), cam2lidar (B, N, 4, 4),
    pretrained: PretrainedQueries or None) -> OccupancyOutput. `pretrained` is required when the interaction is
    enabled and ignored otherwise. The prediction is `logits.argmax(-1)`, in SurroundOcc labels."""

    def __init__(self, cfg: OccupancyConfig):
        super().__init__()
        self.cfg = cfg
        net = cfg.gaussian_net
        self.net = SQSPretrainer(net)
        self.interactions = QueryInteractions(cfg.interaction, net.embed_dims, net.num_layers)
        self.placement = self.interactions.placement
        self.head = GaussianToVoxel(POINT_CLOUD_RANGE[:3], VOXEL_SIZE, GRID, cfg.empty_scalar_init, cfg.pairs_per_chunk)

    @property
    def backbone(self) -> nn.Module:
        """The image backbone (what sqs.train.optim.build_optimizer gives its own learning-rate multiplier)."""
        return self.net.backbone

    def load_backbone(self, state: dict[str, Tensor], source: str = "the checkpoint") -> None:
        """Load backbone + FPN weights from a state dict with `backbone.*` / `fpn.*` keys (a pre-trained
        SQSPretrainer's, or export's backbone.pt); both must fit (sqs/model/image_encoder.py)."""
        self.net.load_encoder(state, source)

    def forward(self, images: Tensor, intrinsics: Tensor, cam2lidar: Tensor,
                pretrained: PretrainedQueries | None = None) -> OccupancyOutput:  # fmt: skip
        interactions = None
        if self.placement:
            if pretrained is None:
                raise ValueError("OccupancyModel: the query interaction is enabled, so `pretrained` (the exported "
                                 "Gaussian queries of these samples) is required")  # fmt: skip
            pretrained = pretrained.to(images.device, self.head.empty_scalar.dtype)  # exported features are float16
            interactions = []
            for i in range(self.cfg.gaussian_net.num_layers):
                at = self.interactions.at(i, pretrained)
                interactions.append(None if at is None else lambda q, g, at=at: at(q, g.means))
        out = self.net(images, intrinsics, cam2lidar, interactions)
        return OccupancyOutput(logits=self.head(out.gaussians), gaussians=out.gaussians)
