"""A run's event log (JSON lines) and its one-line progress of the DAG.

Every event is one JSON object per line in `<root>/_runs/<run_id>/events.jsonl`:
`{"t": unix seconds, "run": id, "event": ..., "node": ..., ...}` with events `run_started`, `cached` (with
`from_run`: also an output another run published while this one waited for its lock), `waiting` (with `holder`
and `holder_run`: the stage's lock is held by another run), `started`, `finished` (with `started`, `finished`,
`seconds`, `key`, `build`), `failed` (with `error`), `skipped` (an upstream failed), and `run_finished` /
`run_failed` / `run_interrupted` (Ctrl-C or SIGTERM, with `pending`). `started`, `waiting` and `finished` name
the Ray node the stage task ran on (`ray_node`, hex id; "" outside Ray), and `finished` of a stage that fans out
into its own tasks adds where those ran (`task_nodes`: Ray node id -> tasks; ingest's shard tasks). Only the
driver writes the file; stage tasks report `started` and `waiting` through the executor.
"""

import json
import sys
import time
from pathlib import Path

# The progress mark of each node state, and the state each node event puts a node in.
MARKS = {"waiting": ".", "running": ">", "cached": "=", "finished": "+", "failed": "!", "skipped": "-"}
STATE_OF = {"started": "running", "cached": "cached", "finished": "finished", "failed": "failed", "skipped": "skipped"}


class EventLog:
    def __init__(self, path: Path, run_id: str, nodes, stream=None, title: str = ""):
        self.path, self.run_id, self.title = Path(path), run_id, title or run_id
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.state = {n: "waiting" for n in nodes}
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.time()
        self._shown = None  # the states last printed

    def emit(self, event: str, node: str | None = None, **fields) -> dict:
        record = {"t": round(time.time(), 3), "run": self.run_id, "event": event}
        if node is not None:
            record["node"] = node
        record.update(fields)
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=str) + "\n")
        if node in self.state and event in STATE_OF:
            self.state[node] = STATE_OF[event]
            if event != "cached":  # cache hits are decided together, before anything runs: shown once
                self.show()
        return record

    def progress(self) -> str:
        """`smoke 12s 1/2 done: synth= ingest>` (= cached, + finished, > running, . waiting, ! failed, - skipped)."""
        done = sum(s in ("cached", "finished") for s in self.state.values())
        nodes = " ".join(f"{n}{MARKS[s]}" for n, s in self.state.items())
        return f"{self.title} {time.time() - self.t0:.0f}s {done}/{len(self.state)} done: {nodes}"

    def show(self, final: bool = False) -> None:
        """Redraw the progress line in place on a terminal; elsewhere print it when a node changes state."""
        states = tuple(self.state.values())
        if getattr(self.stream, "isatty", lambda: False)():
            self.stream.write("\r\033[K" + self.progress() + ("\n" if final else ""))
        elif states != self._shown:
            self.stream.write(self.progress() + "\n")
        self._shown = states
        self.stream.flush()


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
