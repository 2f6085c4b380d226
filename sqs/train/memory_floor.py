"""What one sample of a Gaussian network's training step must hold at least, from its configuration alone, so a
configuration no machine can run is refused when the pipeline loads instead of dying in a worker minutes later
(issue 32, item 6). No torch here: the stages' parameters are read whenever a pipeline is loaded.

The floor counts only tensors a step cannot do without, in float32, for one sample of `cameras` cameras:

    images        cameras x H x W x 3                      the network's input at input_size
    stem          cameras x H/2 x W/2 x 64                 the ResNet stem's output, kept for its backward
    samples       4 M L D bytes a layer (sqs/model/deformable.py), M = K' P cameras / 5.5 valid
                  (Gaussian, point, camera) entries, K' = K or one sampling_chunk; every layer's kept without
                  chunking, one chunk's at a time with it
    gaussians     K (2 D + ffn_dims) a layer                the queries, their residual and FFN widths
    renders       cameras x h x w x 5, twice                RGB, depth and alpha at render_size and their targets

It is a floor, not the step: the paper pre-training preset's floor is 1.8 GiB where docs/scale.md measures a
step's 15 GiB.
A floor over MEMORY_LIMIT_BYTES cannot run anywhere: a sample is one device's, and no GPU holds that much.
"""

from __future__ import annotations

MEMORY_LIMIT_BYTES = 192 * 2**30  # the largest single-GPU memory sold (B200, 192 GB); a step's sample is on one
CAMERAS = 6  # nuScenes' ring, the synthetic datasets' too; a dataset with more cameras holds more
VISIBLE_SHARE = 1 / 5.5  # of the (Gaussian, point, camera) entries, on a six-camera ring (sqs/model/deformable.py)
FLOAT = 4  # bytes
STEM_CHANNELS = 64
WHAT = {"images": "input images", "stem": "backbone stem's activations",
        "samples": "deformable attention's samples", "gaussians": "Gaussians' query states",
        "renders": "renders and their targets"}


def step_floor(model, input_size: tuple[int, int], render_size: tuple[int, int] | None = None,
               cameras: int = CAMERAS) -> dict[str, int]:
    """Bytes a training step holds at least per sample, by part (the keys of the module's table), for `model` (a
    ModelConfig) on `input_size` (H, W) images rendered at `render_size` (h, w; None: no rendering, as in
    occupancy fine-tuning)."""
    height, width = input_size
    points = len(model.fixed_points) + model.num_learnable_points
    levels = len(model.fpn_strides)
    chunked = 0 < model.sampling_chunk < model.num_gaussians
    sampled = model.sampling_chunk if chunked else model.num_gaussians
    per_layer = FLOAT * sampled * points * cameras * VISIBLE_SHARE * levels * model.embed_dims
    parts = {
        "images": FLOAT * cameras * height * width * 3,
        "stem": FLOAT * cameras * (height // 2) * (width // 2) * STEM_CHANNELS,
        "samples": per_layer * (1 if chunked else model.num_layers),
        "gaussians": FLOAT * model.num_gaussians * (2 * model.embed_dims + model.ffn_dims) * model.num_layers,
        "renders": 0 if render_size is None else FLOAT * cameras * render_size[0] * render_size[1] * 5 * 2,
    }
    return {name: int(value) for name, value in parts.items()}


def check_step_floor(where: str, model, input_size: tuple[int, int],
                     render_size: tuple[int, int] | None = None) -> None:
    """ValueError naming `where` when one sample's floor (`step_floor`) exceeds MEMORY_LIMIT_BYTES, with its
    largest part and the fields that set it."""
    parts = step_floor(model, input_size, render_size)
    total = sum(parts.values())
    if total <= MEMORY_LIMIT_BYTES:
        return
    largest = max(parts, key=parts.get)
    levers = {"images": ("input_size",), "stem": ("input_size",), "renders": ("loss.render_size",),
              "samples": ("model.sampling_chunk", "model.num_gaussians", "model.num_layers"),
              "gaussians": ("model.num_gaussians", "model.embed_dims", "model.ffn_dims")}[largest]
    raise ValueError(f"{where}: one sample of a step holds at least {total / 2**30:,.0f} GiB, more than the "
                     f"{MEMORY_LIMIT_BYTES / 2**30:.0f} GiB of the largest GPU; most of it is the {WHAT[largest]} "
                     f"({parts[largest] / 2**30:,.0f} GiB), set by {', '.join(f'{where}.{f}' for f in levers)} "
                     "(sqs/train/memory_floor.py)")
