"""How far a long stage has come: its work counted toward a total, with its rate and the time left, reported a
few times a minute (standard library only, so every floor may report and the command line may show it).

    meter = Meter(total, report, unit="step", per_unit=batch_size)   # in the stage's loop (any process)
    meter.update(done, loss=0.41)                                     # every step: cheap; reports when due
    describe(fields)                                                  # "45/120 2.3 s/step ETA 3m"

`report` is what the pipeline hands a stage (sqs/pipeline/runner.py: a `Throttle` around the sink that carries
`progress` events to the run's event log); it takes the fields as keywords: done, total, unit, seconds_per_unit,
per_s (samples a second), eta_s, and whatever the stage adds (loss). The meter reports every update and leaves
the rate to the throttle, so a stage never decides how often a person is told.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

EVERY_S = 15.0  # four lines a minute: often enough to see a run move, rare enough for a log read by a person


class Throttle:
    """A report function that passes on the first call, the last (done == total) and at most one call every
    `every_s` seconds in between, dropping the others and any that repeats the count last passed (it says nothing
    new). Picklable when its sink is, so it can travel into a Ray Train worker; each copy throttles its own calls."""

    def __init__(self, sink: Callable[..., None], every_s: float = EVERY_S):
        self.sink, self.every_s, self.last, self.done = sink, every_s, None, None

    def __call__(self, **fields) -> None:
        now = time.monotonic()
        final = fields.get("total") is not None and fields.get("done") == fields.get("total")
        if self.last is not None and (fields.get("done") == self.done or now - self.last < self.every_s and not final):
            return
        self.last, self.done = now, fields.get("done")
        try:
            self.sink(**fields)
        except Exception:  # noqa: BLE001 - telling a person how far it got must never fail the work
            pass


class Meter:
    """Counts `done` of `total` units (steps, samples) and reports the rate and the time left.

    The rate is measured from the first update on, not from the start: the first step pays for warm-up (and a
    resumed run starts past zero), so counting from it would understate the speed for the whole run."""

    def __init__(self, total: int, report: Callable[..., None] | None, unit: str = "step", per_unit: int = 1):
        self.total, self.report, self.unit, self.per_unit = total, report, unit, per_unit
        self.first = None  # (done, time) at the first update

    def update(self, done: int, **fields) -> None:
        if self.report is None:
            return
        now = time.monotonic()
        if self.first is None:
            self.first = (done, now)
        counted, seconds = done - self.first[0], now - self.first[1]
        rate = {}
        if counted > 0 and seconds > 0:
            per = seconds / counted
            rate = {"seconds_per_unit": round(per, 4), "per_s": round(self.per_unit / per, 3),
                    "eta_s": round(per * (self.total - done), 1)}
        self.report(done=done, total=self.total, unit=self.unit, **rate, **fields)


def describe(fields: dict) -> str:
    """`45/120 2.3 s/step ETA 3m`, `320/1000 samples 41.0/s ETA 17s`, `loss 0.412` when the stage gives one."""
    unit = fields.get("unit", "step")
    text = f"{fields.get('done')}/{fields.get('total')}" + ("" if unit == "step" else f" {unit}s")
    per = fields.get("seconds_per_unit")
    if isinstance(per, (int, float)) and per > 0:
        text += f" {per:.2g} s/step" if unit == "step" else f" {1 / per:.3g}/s"
    loss = fields.get("loss")
    if isinstance(loss, (int, float)) and math.isfinite(loss):
        text += f" loss {loss:.4g}"
    eta = fields.get("eta_s")
    if isinstance(eta, (int, float)) and math.isfinite(eta):
        text += f" ETA {duration(eta)}"
    return text


def duration(seconds: float) -> str:
    """`42s`, `3m`, `1h05m`: as a person reads a time left."""
    seconds = max(0, round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{round(seconds / 60)}m"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
