"""What the verbs share: argument types, the pipeline options, SIGTERM as Ctrl-C, joining Ray."""

import argparse
import math

class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C."""


TERMINATED = []  # set by the handler: Ray may re-raise the handler's exception as a plain KeyboardInterrupt


def on_sigterm(signum, frame):
    TERMINATED.append(signum)
    raise Terminated()


def image_size(text: str) -> tuple[int, int]:
    """`HxW`, e.g. 256x704."""
    h, sep, w = text.lower().partition("x")
    if not sep or not h.isdigit() or not w.isdigit() or int(h) <= 0 or int(w) <= 0:
        raise argparse.ArgumentTypeError(f"expected HxW in pixels, e.g. 256x704, got {text!r}")
    return int(h), int(w)


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(text)


def jpeg_quality(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 100:
        raise argparse.ArgumentTypeError(f"expected a JPEG quality 1-100, got {text!r}")
    return int(text)


def lock_timeout(text: str) -> float:
    """Seconds, finite and > 0: with 0 a second run takes over a live lock at once, with NaN or infinity a dead
    run's lock is never taken over (sqs.pipeline.lock.check_timeout says the same to callers in Python)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds > 0, got {text!r}")
    return value



def pipeline_options(p, positional: bool) -> None:
    """The pipeline file (positional, or -p for `sqs stage`), --root and --set."""
    if positional:
        p.add_argument("pipeline", metavar="PIPELINE.toml", help="pipeline file")
    else:
        p.add_argument("-p", "--pipeline", required=True, metavar="PIPELINE.toml", help="pipeline file")
    p.add_argument("--root", default=None, metavar="DIR|URI", help="run root (default: the file's `root`)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="override a stage parameter (TOML value); repeatable")


def init_ray() -> None:
    """Join the cluster a `ray job submit` or RAY_ADDRESS points at, else start a local Ray."""
    import logging

    import ray

    if not ray.is_initialized():
        # Stage output goes to each stage's log file; keeping it off the driver keeps the progress line readable.
        ray.init(log_to_driver=False, logging_level=logging.WARNING)

