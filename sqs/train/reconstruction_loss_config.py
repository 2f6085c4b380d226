"""The reconstruction loss's configuration (LossConfig); no torch here (pre-training's presets,
sqs/train/pretrain_config.py, hold their render sizes). The loss is
sqs/train/reconstruction_loss.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from sqs.config import IMAGE_SIDE, INCREASING, NON_NEGATIVE, POSITIVE, OneOf

OBJECTIVES = ("rgb", "depth", "both")
DEPTH_MODES = ("accumulated", "expected")
# the renderer's backends (sqs.model.splat.render.BACKENDS; tests/test_faults.py holds the two the same)
BACKENDS = ("auto", "torch", "gsplat", "dense")


@dataclass(frozen=True)
class LossConfig:
    """objective: "rgb", "depth" or "both"; rgb_weight ω₁, depth_weight ω₂; render_size (h, w) pixels;
    depth_range [min, max) metres of LiDAR depths used; near / far: the renderer's culling planes, metres;
    backend: the renderer's backend ("auto": gsplat on CUDA when installed, else the torch reference; "torch",
        "gsplat", or "dense", the brute-force one of the tests).
    depth_mode: "accumulated", Σ z α T as the paper's fork renders it (too short wherever α < 1, so the loss can fix
        a depth error by opacity instead of moving the Gaussians), or "expected", Σ z α T / Σ α T, the depth of
        what the pixel shows whatever its opacity.
    opacity_weight: ω₃ of a sparsity term ω₃ · mean opacity (0, the paper's loss, leaves it out): a Gaussian that
        no camera sees gets no other gradient, keeps the opacity its head gives it and floats off every surface;
        the term makes such Gaussians transparent, which fine-tuning's opacity threshold then filters.
    coverage_weight: ω₄ of a coverage term ω₄ · mean (1 - α) over the pixels with a LiDAR return (0, the paper's
        loss, leaves it out). A return says the pixel shows a surface, so its alpha should be 1; under the
        accumulated depth Σ z α T a pixel at α = 0.55 matches its LiDAR depth with Gaussians 1.8 x as far
        (measured on pipelines/geometry.toml: docs/results.md, "The amortised gate"), and the term takes that
        way out away."""

    objective: str = "both"
    rgb_weight: Annotated[float, NON_NEGATIVE] = 1.0
    depth_weight: Annotated[float, NON_NEGATIVE] = 0.05
    render_size: Annotated[tuple[int, int], IMAGE_SIDE] = (432, 800)
    depth_range: Annotated[tuple[float, float], POSITIVE, INCREASING] = (1.0, 50.0)
    near: Annotated[float, POSITIVE] = 0.1
    far: Annotated[float, POSITIVE] = 64.0
    backend: Annotated[str, OneOf(BACKENDS)] = "auto"
    opacity_weight: Annotated[float, NON_NEGATIVE] = 0.0
    depth_mode: Annotated[str, OneOf(DEPTH_MODES)] = "accumulated"
    coverage_weight: Annotated[float, NON_NEGATIVE] = 0.0

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective: expected one of {OBJECTIVES}, got {self.objective!r}")
