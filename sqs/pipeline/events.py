"""A run's event log (JSON lines) and its one-line progress of the DAG.

Every event is one JSON object per line in `<root>/_runs/<run_id>/events.jsonl`:
`{"t": unix seconds, "run": id, "event": ..., "node": ..., ...}` with events `run_started`, `cached` (with
`from_run`: also an output another run published while this one waited for its lock), `waiting` (with `holder`
and `holder_run`: the stage's lock is held by another run), `started`, `finished` (with `started`, `finished`,
`seconds`, `key`, `build`), `failed` (with `error`), `skipped` (an upstream failed), and `run_finished` /
`run_failed` / `run_interrupted` (Ctrl-C or SIGTERM, with `pending`), and `progress` while a stage runs (done,
total, unit, seconds_per_unit, per_s, eta_s, and the loss of a training stage: sqs/progress.py, a few a minute).
`started`, `waiting` and `finished` name
the Ray node the stage task ran on (`ray_node`, hex id; "" outside Ray), and `finished` of a stage that fans out
into its own tasks adds where those ran (`task_nodes`: Ray node id -> tasks; ingest's shard tasks). The driver
writes the file; stage tasks, their Ray Train workers and their own tasks report `started`, `waiting` and
`progress` through the executor's queue (`sqs stage`, one process on one machine, appends `progress` straight to
the file: `EventFile`).

The driver shows the run as one line (`EventLog.show`): redrawn in place on a terminal, printed as a plain line
at each change (and each progress event) elsewhere; `display="json"` writes the events themselves, one JSON
object a line, and `"quiet"` nothing.
"""

import json
import sys
import time
from pathlib import Path

from sqs.progress import describe

# The progress mark of each node state, and the state each node event puts a node in.
MARKS = {"waiting": ".", "running": ">", "cached": "=", "finished": "+", "failed": "!", "skipped": "-"}
STATE_OF = {"started": "running", "cached": "cached", "finished": "finished", "failed": "failed", "skipped": "skipped"}


class EventLog:
    def __init__(self, path: Path, run_id: str, nodes, stream=None, title: str = "", display: str = "line"):
        self.path, self.run_id, self.title, self.display = Path(path), run_id, title or run_id, display
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.state = {n: "waiting" for n in nodes}
        self.how_far = {}  # node -> its latest progress event, while it runs
        self.stream = (sys.stdout if display == "json" else sys.stderr) if stream is None else stream
        self.t0 = time.time()
        self._shown = None  # the line last printed

    def emit(self, event: str, node: str | None = None, **fields) -> dict:
        record = {"t": round(time.time(), 3), "run": self.run_id, "event": event}
        if node is not None:
            record["node"] = node
        record.update(fields)
        line = json.dumps(record, default=str)
        with open(self.path, "a") as f:
            f.write(line + "\n")
        if self.display == "json":
            self.stream.write(line + "\n")
            self.stream.flush()
        if event == "progress" and self.state.get(node) == "running":
            self.how_far[node] = record
            self.show()
        elif node in self.state and event in STATE_OF:
            self.state[node] = STATE_OF[event]
            self.how_far.pop(node, None)
            if event != "cached":  # cache hits are decided together, before anything runs: shown once
                self.show()
        return record

    def progress(self) -> str:
        """`smoke 12s 1/2 done: synth= ingest> | ingest 320/1000 samples 41/s ETA 17s` (= cached, + finished,
        > running, . waiting, ! failed, - skipped), with how far each running stage has come."""
        return f"{self.title} {time.time() - self.t0:.0f}s {self._states()}"

    def _states(self) -> str:
        done = sum(s in ("cached", "finished") for s in self.state.values())
        nodes = " ".join(f"{n}{MARKS[s]}" for n, s in self.state.items())
        running = "".join(f" | {n} {describe(fields)}" for n, fields in self.how_far.items())
        return f"{done}/{len(self.state)} done: {nodes}{running}"

    def show(self, final: bool = False) -> None:
        """Redraw the progress line in place on a terminal; elsewhere print it when it changes (a node's state or
        a running stage's progress; not the clock)."""
        if self.display != "line":
            return
        states = self._states()
        if self._tty():
            self.stream.write("\r\033[K" + self.progress() + ("\n" if final else ""))
        elif states != self._shown:
            self.stream.write(self.progress() + "\n")
        self._shown = states
        self.stream.flush()

    def note(self, text: str) -> None:
        """One line for the person watching (the TensorBoard command), above the redrawn progress line."""
        if self.display != "line":
            return
        self.stream.write(("\r\033[K" if self._tty() else "") + text + "\n")
        self.show()

    def _tty(self) -> bool:
        return getattr(self.stream, "isatty", lambda: False)()


class EventFile:
    """A stage's `report(event, **fields)` that appends to the run's event log itself: for `sqs stage`, whose
    stage and Ray Train workers run on the driver's machine (one line per write, so appends from several
    processes do not interleave). Picklable, unlike the EventLog that prints."""

    def __init__(self, path: Path, run_id: str, node: str):
        self.path, self.run_id, self.node = Path(path), run_id, node

    def __call__(self, event: str, **fields) -> None:
        record = {"t": round(time.time(), 3), "run": self.run_id, "event": event, "node": self.node, **fields}
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=str) + "\n")


def read_events(path) -> list:
    """The events of one run, oldest first (see `parse_events`)."""
    return parse_events(Path(path).read_bytes(), str(path))


def run_events(store, run_id: str) -> list:
    """A run's events so far from its store (cache.Store): the driver writes them into the root when it is
    local; with a remote root they are uploaded when the run ends, so mid-run there are none to read."""
    local = store.local_run_dir(run_id) / "events.jsonl"
    if local.is_file():
        return read_events(local)
    path = store.run_path(run_id, "events.jsonl")
    try:
        with store.fs.open_input_stream(path) as f:
            return parse_events(f.read(), store.address(path))
    except (FileNotFoundError, OSError):
        return []


def parse_events(data: bytes, where: str) -> list:
    """The events in the bytes of an event log. A last line that is not an event is skipped: the driver appends
    one line per event, so a killed driver or a full disk leaves at most the last one torn. A bad line before it
    is damage, not a torn write: ValueError naming the file and the line."""
    lines = data.decode("utf-8", errors="replace").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    events = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        event = _event(line)
        if event is not None:
            events.append(event)
        elif number < len(lines):
            raise ValueError(f"{where} line {number}: not an event (a JSON object with 't' and 'event'): "
                             f"{line[:80]!r}")
    return events


def _event(line: str) -> dict | None:
    try:
        event = json.loads(line)
    except ValueError:
        return None
    ok = isinstance(event, dict) and isinstance(event.get("t"), (int, float)) and isinstance(event.get("event"), str)
    return event if ok else None
