"""Gaussian queries: K learnable anchors (raw, "logit" space) paired with zero query features, and their decoding.

An anchor is one row of raw numbers, laid out as in GaussianFormer's lifter with SQS's colour appended
(docs/reference-model.md §2.2, §3.1):

    [ xyz 3 | scale 3 | quat 4 (w, x, y, z) | opacity 1 | colour | semantics ]

opacity is present unless `has_opacity=False` (GaussianFormer-144000's `include_opa=False`: every Gaussian is
then decoded with opacity 1, what its head substitutes for the missing column). colour (present unless
`has_color=False`) is 3 numbers (RGB, `sh_degree=None`) or (deg + 1)² x 3 spherical-harmonic
coefficients, coefficient-major (coefficient 0's RGB, then coefficient 1's, ...: the renderer's (..., K, 3) order;
the SQS fork stores them channel-major). Decoding (`decode_anchor`):
- means = pc_min + sigmoid(xyz) * (pc_max - pc_min), metres in the LiDAR frame;
- scales = s_min + sigmoid(scale) * (s_max - s_min), metres;
- quats = quat / |quat|;
- opacities = sigmoid(opacity), or ones without an opacity column;
- colours: RGB = sigmoid(colour) in [0, 1]; SH coefficients are multiplied by the SQS fork's `sh_mask`
  (1 for degree 0, 0.1 * 0.25**l for degree l >= 1) so that view dependence starts small;
- semantics (`num_semantics` > 0, the occupancy model's Gaussians): softplus(semantics), non-negative class
  scores (GaussianFormer-25600's activation), or the raw numbers as they are with
  `semantics_activation="identity"` (GaussianFormer-144000's `semantics_activation='identity'`).
The sigmoids clamp their input to +-9.21 (GaussianFormer's `safe_sigmoid`), keeping inverse sigmoids finite.

Initialisation (GaussianFormer's lifter): xyz and scale are logit(U(0, 1)), i.e. uniform in the point-cloud and
scale ranges; quat = (1, 0, 0, 0); opacity logit 0 (0.5); colour N(0, 1) (the fork's SH init, also used for RGB);
semantics N(0, 1) (GaussianFormer's lifter).
The anchors are learnable; the query features are zeros and not learnable (`feat_grad=False`).
Pre-training uses no semantic channels (SQS's reconstruction loss does not use them); the occupancy model's
Gaussians have semantics and no colour (`AnchorLayout(num_semantics=..., has_color=False)`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sqs.model.pretrainer_config import SEMANTICS_ACTIVATIONS

LOGIT_CLAMP = 9.21  # sigmoid(9.21) = 1 - 1e-4: GaussianFormer's safe_sigmoid bound


@dataclass
class Gaussians:
    """A batch of 3D Gaussians, what the renderer consumes. All 3D in the sample's LiDAR frame.

    means: (B, K, 3) metres. quats: (B, K, 4) unit quaternions w, x, y, z; Σ = R S Sᵀ Rᵀ.
    scales: (B, K, 3) standard deviations along the rotated axes, metres. opacities: (B, K) in (0, 1).
    colors: (B, K, 3) RGB in (0, 1), or (B, K, (deg + 1)², 3) SH coefficients (renderer convention: colour =
    max(0, 0.5 + Σ c_i Y_i(dir))); None for Gaussians without colour.
    semantics: (B, K, S) class scores (non-negative under softplus, any sign under the identity activation), or
    None for Gaussians without semantics.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor | None
    semantics: Tensor | None = None

    @property
    def sh_degree(self) -> int | None:
        """None for RGB colours (or none), else the SH degree."""
        return None if self.colors is None or self.colors.dim() == 3 else math.isqrt(self.colors.shape[-2]) - 1


@dataclass(frozen=True)
class AnchorLayout:
    """Where each attribute sits in an anchor row and how its semantics decode: `sh_degree=None` means RGB colour,
    `has_color=False` none; `has_opacity=False` drops the opacity column (opacity 1); `num_semantics` class scores
    follow the colour, decoded by `semantics_activation` ("softplus" or "identity")."""

    sh_degree: int | None = None
    num_semantics: int = 0
    has_color: bool = True
    has_opacity: bool = True
    semantics_activation: str = "softplus"

    def __post_init__(self):
        if self.sh_degree is not None and not 0 <= self.sh_degree <= 3:
            raise ValueError(f"sh_degree: expected None (RGB) or 0..3 (the renderer's SH degrees), "
                             f"got {self.sh_degree}")  # fmt: skip
        if self.num_semantics < 0:
            raise ValueError(f"num_semantics: expected >= 0, got {self.num_semantics}")
        if self.semantics_activation not in SEMANTICS_ACTIVATIONS:
            raise ValueError(f"semantics_activation: expected one of {SEMANTICS_ACTIVATIONS}, "
                             f"got {self.semantics_activation!r}")  # fmt: skip

    xyz = slice(0, 3)
    scale = slice(3, 6)
    quat = slice(6, 10)

    @property
    def opacity(self) -> slice:
        """The opacity number (an empty slice without opacity)."""
        return slice(10, 11 if self.has_opacity else 10)

    @property
    def num_sh(self) -> int:
        """SH coefficients per colour channel (1 for RGB)."""
        return 1 if self.sh_degree is None else (self.sh_degree + 1) ** 2

    @property
    def color(self) -> slice:
        """The colour numbers (an empty slice without colour)."""
        start = self.opacity.stop
        return slice(start, start + 3 * self.num_sh if self.has_color else start)

    @property
    def semantics(self) -> slice:
        return slice(self.color.stop, self.color.stop + self.num_semantics)

    @property
    def dims(self) -> int:
        return self.semantics.stop

    def parts(self) -> dict[str, slice]:
        """Name -> slice, in row order (what the anchor encoder embeds one by one)."""
        parts = {"xyz": self.xyz, "scale": self.scale, "quat": self.quat}
        if self.has_opacity:
            parts["opacity"] = self.opacity
        if self.has_color:
            parts["color"] = self.color
        if self.num_semantics:
            parts["semantics"] = self.semantics
        return parts


def safe_sigmoid(x: Tensor) -> Tensor:
    return torch.sigmoid(x.clamp(-LOGIT_CLAMP, LOGIT_CLAMP))


def inverse_sigmoid(p: Tensor, eps: float = 1e-4) -> Tensor:
    p = p.clamp(eps, 1 - eps)
    return torch.log(p / (1 - p))


def sh_mask(sh_degree: int, device=None, dtype=None) -> Tensor:
    """(deg + 1)² multipliers: 1 for degree 0, 0.1 * 0.25**l for degree l (the SQS fork's refine module)."""
    degrees = torch.tensor([math.isqrt(i) for i in range((sh_degree + 1) ** 2)], dtype=torch.float64)
    mask = torch.where(degrees == 0, 1.0, 0.1 * 0.25**degrees)
    return mask.to(device=device, dtype=dtype)


def decode_anchor(anchor: Tensor, layout: AnchorLayout, pc_range: Sequence[float],
                  scale_range: Sequence[float]) -> Gaussians:  # fmt: skip
    """Raw anchors (B, K, layout.dims) -> metric Gaussians (see the module docstring for each activation).

    pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres; scale_range: (s_min, s_max) metres.
    """
    lo = anchor.new_tensor(pc_range[:3])
    hi = anchor.new_tensor(pc_range[3:])
    means = lo + safe_sigmoid(anchor[..., layout.xyz]) * (hi - lo)
    s_min, s_max = scale_range
    scales = s_min + safe_sigmoid(anchor[..., layout.scale]) * (s_max - s_min)
    quats = nn.functional.normalize(anchor[..., layout.quat], dim=-1)
    if layout.has_opacity:
        opacities = safe_sigmoid(anchor[..., layout.opacity]).squeeze(-1)
    else:  # constant ones, no gradient: what GaussianFormer's head uses for a layout without opacity
        opacities = anchor.new_ones(anchor.shape[:-1])
    raw_color = anchor[..., layout.color]
    if not layout.has_color:
        colors = None
    elif layout.sh_degree is None:
        colors = safe_sigmoid(raw_color)
    else:
        coeffs = raw_color.unflatten(-1, (layout.num_sh, 3))
        colors = coeffs * sh_mask(layout.sh_degree, anchor.device, anchor.dtype)[:, None]
    semantics = None
    if layout.num_semantics:
        raw = anchor[..., layout.semantics]
        semantics = nn.functional.softplus(raw) if layout.semantics_activation == "softplus" else raw
    return Gaussians(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                     semantics=semantics)


class GaussianAnchors(nn.Module):
    """K learnable anchors in raw space, and the zero query features that go with them.

    forward(batch_size) -> (anchor (B, K, layout.dims), features (B, K, D) zeros); the anchor rows are the
    same learnable parameter for every sample of the batch.
    """

    def __init__(self, num_gaussians: int, embed_dims: int, layout: AnchorLayout):
        super().__init__()
        self.layout, self.embed_dims = layout, embed_dims
        self.anchor = nn.Parameter(torch.empty(num_gaussians, layout.dims))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        k, lay = self.anchor.shape[0], self.layout
        with torch.no_grad():
            self.anchor[:, lay.xyz] = inverse_sigmoid(torch.rand(k, 3))
            self.anchor[:, lay.scale] = inverse_sigmoid(torch.rand(k, 3))
            self.anchor[:, lay.quat] = torch.tensor([1.0, 0.0, 0.0, 0.0])
            self.anchor[:, lay.opacity] = 0.0
            self.anchor[:, lay.color] = torch.randn(k, lay.color.stop - lay.color.start)
            self.anchor[:, lay.semantics] = torch.randn(k, lay.num_semantics)

    @property
    def num_gaussians(self) -> int:
        return self.anchor.shape[0]

    def forward(self, batch_size: int) -> tuple[Tensor, Tensor]:
        anchor = self.anchor[None].expand(batch_size, -1, -1)
        features = self.anchor.new_zeros(batch_size, self.num_gaussians, self.embed_dims)
        return anchor, features
