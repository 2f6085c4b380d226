"""What the verbs share: argument types, the pipeline options, SIGTERM as Ctrl-C, joining Ray."""

import argparse
import contextlib
import math
import re
import sys
from pathlib import Path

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


def positive_seconds(text: str) -> float:
    """Seconds, finite and > 0. A lock timeout of 0 would take over a live lock at once, NaN or infinity would
    never take over a dead run's (sqs.pipeline.lock.check_timeout says the same to callers in Python); a
    progress interval of 0 would send an event every step."""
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



# A line Ray prints on the driver for a process of its own: `(raylet) WARNING: 8 PYTHON worker processes have been
# started ...`, `(autoscaler +2s) ...`, `(sqs:pretrain pid=123, ip=...) ...`, maybe inside colour codes.
RAY_LINE = re.compile(r"^(\x1b\[[0-9;]*m)*\((raylet|autoscaler[^)]*|[^()\n]*pid=\d+[^)]*)\)")
COLOUR = re.compile(r"\x1b\[[0-9;]*m")  # kept out of the log file, which is read in an editor


class RayNoise:
    """A text stream that passes everything on to `stream` except Ray's own lines (RAY_LINE), which go to `sink`.
    Text that may begin such a line is held until its newline; anything else passes at once, so a progress line
    redrawn with a carriage return and no newline still shows."""

    def __init__(self, stream, sink):
        self.stream, self.sink, self.held = stream, sink, ""

    def write(self, text: str) -> int:
        if not self.held and not text.startswith(("(", "\x1b[")):
            return self.stream.write(text)
        self.held += text
        while "\n" in self.held:
            line, self.held = self.held.split("\n", 1)
            if RAY_LINE.match(line):
                self.sink.write(COLOUR.sub("", line) + "\n")
            else:
                self.stream.write(line + "\n")
        if self.held and not self.held.startswith(("(", "\x1b[")):
            self.stream.write(self.held)
            self.held = ""
        return len(text)

    def flush(self) -> None:
        if self.held and not RAY_LINE.match(self.held):  # not Ray's after all: do not keep it from the person
            self.stream.write(self.held)
            self.held = ""
        self.stream.flush()

    def isatty(self) -> bool:
        return self.stream.isatty()

    def __getattr__(self, name):  # fileno, encoding, ...: the original stream's
        return getattr(self.stream, name)


@contextlib.contextmanager
def ray_noise_into(path: Path):
    """Keep Ray's own output off the terminal for the duration, appending it to `path` (the run's logs/ray.log):
    the lines the driver prints for Ray's processes (the raylet's worker-start warning, which no setting turns
    off) and the `ray` logger's records (its warnings at connect, the auth-token notes)."""
    import logging

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", buffering=1) as sink:
        saved = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = RayNoise(sys.stdout, sink), RayNoise(sys.stderr, sink)
        handlers = [h for h in logging.getLogger("ray").handlers if isinstance(h, logging.StreamHandler)]
        streams = [h.setStream(sink) for h in handlers]
        try:
            yield
        finally:
            for handler, stream in zip(handlers, streams):
                handler.setStream(stream)
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            sys.stdout, sys.stderr = saved
