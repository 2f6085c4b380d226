"""What a fine-tuning run takes from pre-training: its `mode`, the same four for every head (the paper's Table 3
rows for occupancy, Table 2's for detection). No torch here.

    scratch   the task model alone: no SQS pre-training at all (its backbone from `backbone_weights`, or random);
    backbone  the backbone + FPN start from the pre-trained ones (the export's backbone.pt);
    queries   the query interaction reads the exported Gaussian queries; the backbone starts as in scratch;
    sqs       both.
A pipeline runs the modes as parallel branches (`variants = ["scratch", "sqs"]`); a branch whose table leaves
`mode` empty takes its variant label as the mode.
"""

MODES = ("scratch", "backbone", "queries", "sqs")


def check_mode(mode: str, where: str, empty_ok: bool = True) -> None:
    """Refuse a mode outside MODES ("" means "the branch's label" where `empty_ok`), naming `where`."""
    if (mode or not empty_ok) and mode not in MODES:
        raise ValueError(f"{where}.mode: expected one of {MODES} (set it, or run as a pipeline variant of that "
                         f"name), got {mode!r}")  # fmt: skip


def loads_backbone(mode: str) -> bool:
    return mode in ("backbone", "sqs")


def uses_queries(mode: str) -> bool:
    return mode in ("queries", "sqs")
