"""One writer per output: a lock file per stage key, with a heartbeat, in the run root.

`<root>/<stage>/<key>.lock` is a small JSON file, `{"run", "host", "pid", "token", "heartbeat"}` (heartbeat in
unix seconds). A run takes it before computing the output and releases it after publishing; a thread rewrites
the heartbeat every `timeout_s / 4` seconds while it is held. Another run that wants the key waits, saying who
holds it, and then finds the output published (a cache hit) or computes it itself. A lock whose heartbeat is
older than `timeout_s` (a killed run) is taken over. A lock file that cannot be read (empty or half-written, as a
crash or a full disk leaves it; not a JSON object; a heartbeat that is not a number, or further in the future than
`timeout_s`) is dated by its file's mtime instead, so it too is taken over once it is older than `timeout_s`.
`timeout_s` is a finite number of seconds > 0: with 0 a second run would take over a live lock at once.
Temporary folders of a key (`.tmp-<key>-*`, the key's work folder) are touched only by the lock's holder, so a
run never deletes what another live run is writing.

How the lock is created:
- local root: `os.open(O_CREAT | O_EXCL)`, atomic on one filesystem (NFS v3 and later too). A stale lock is
  first renamed aside (only one taker's rename succeeds), then created anew.
- object store (any other pyarrow filesystem): pyarrow exposes no conditional create, so the lock is written if
  absent, then read back after SETTLE_S; it is held if the read-back carries this taker's token. Two takers
  whose check-then-write gaps overlap by more than SETTLE_S could both believe they hold it; the heartbeat
  thread re-reads the file on every beat and reports `lost` when another token is there, and the runner then
  publishes nothing. On a strongly consistent store (S3, GCS, Azure) that is the guarantee: at most one
  publisher per key, and at worst one wasted computation.

The same helper (`FileLock` on a local path) guards standalone `sqs ingest --out DIR` (`DIR/.lock`).
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
import uuid
from pathlib import Path

import pyarrow.fs as pafs

SETTLE_S = 1.0
POLL_S = 0.5


class LockLost(RuntimeError):
    """Another writer took the lock over while this one held it (its heartbeat looked stale)."""


def check_timeout(timeout_s, what: str = "lock timeout") -> float:
    """`timeout_s` as a float; ValueError unless it is a finite number of seconds > 0."""
    if not _finite(timeout_s) or timeout_s <= 0:
        raise ValueError(f"{what}: expected a finite number of seconds > 0, got {timeout_s!r}")
    return float(timeout_s)


class FileLock:
    """A lock file at `path` in `fs` (local, or any pyarrow filesystem)."""

    def __init__(self, fs: pafs.FileSystem, path: str, run_id: str = "", timeout_s: float = 120.0):
        self.fs, self.path, self.run_id = fs, path, run_id
        self.timeout_s = check_timeout(timeout_s, f"{path}: lock timeout")
        self.local = isinstance(fs, pafs.LocalFileSystem)
        self.token = uuid.uuid4().hex
        self.lost = False
        self._stop = threading.Event()
        self._thread = None

    @classmethod
    def at(cls, path: str | Path, run_id: str = "", timeout_s: float = 120.0) -> "FileLock":
        return cls(pafs.LocalFileSystem(), str(Path(path).resolve()), run_id, timeout_s)

    def record(self) -> dict:
        return {"run": self.run_id, "host": socket.gethostname(), "pid": os.getpid(), "token": self.token,
                "heartbeat": time.time()}

    # -- reading ---------------------------------------------------------------------------------------------

    def holder(self) -> dict | None:
        """The lock file's record, or None when nobody holds it (see `parse` for one that cannot be read)."""
        try:
            with self.fs.open_input_stream(self.path) as f:
                data = f.read()
            return self.parse(data, lambda: self._mtime(self.path))
        except FileNotFoundError:
            return None
        except OSError as e:  # a folder in its place, no permission: nothing a wait would cure
            raise OSError(f"{self.path}: cannot read the lock ({e})") from e

    def parse(self, data: bytes, mtime) -> dict:
        """The record in a lock file's bytes. One that is empty or half-written (a taker between create and write,
        a crash, a full disk), not an object, or whose heartbeat is no number or lies more than `timeout_s` ahead
        (a wrong clock) gets the file's `mtime()` as heartbeat and `unreadable` saying why: it then turns stale
        like a dead holder's instead of blocking every later run."""
        why = _unreadable(data, self.timeout_s)
        if why is None:
            return json.loads(data)
        return {"run": "?", "host": "?", "pid": 0, "token": "", "heartbeat": mtime(), "unreadable": why}

    def is_stale(self, record: dict) -> bool:
        age = time.time() - record["heartbeat"]
        # Dated more than timeout_s ahead: only an unreadable record can be (by its file's mtime: a wrong clock,
        # a `touch`), and waiting for that date could be waiting for ever.
        return age > self.timeout_s or age < -self.timeout_s

    def _mtime(self, path: str) -> float:
        """The file's modification time in unix seconds; 0 (stale) where the filesystem gives none: there a lock
        is written whole in one request, so an unreadable one is not a write in progress."""
        mtime = self.fs.get_file_info(path).mtime
        return mtime.timestamp() if mtime is not None else 0.0

    # -- taking ----------------------------------------------------------------------------------------------

    def try_acquire(self) -> dict | None:
        """Take the lock if free or stale; None when taken, else the live holder's record."""
        record = self.holder()
        if record is not None and not self.is_stale(record):
            return record
        if record is not None:
            self._remove_stale(record)
        if self._create():
            self._start_heartbeat()
            return None
        return self.holder() or {"run": "?", "host": "?", "pid": 0, "heartbeat": time.time()}

    def acquire(self, on_wait=None, poll_s: float = POLL_S) -> None:
        """Block until the lock is held; `on_wait(holder)` is called once per holder this waits for."""
        told = None
        while True:
            holder = self.try_acquire()
            if holder is None:
                return
            if on_wait is not None and holder.get("token") != told:
                told = holder.get("token")
                on_wait(holder)
            time.sleep(poll_s)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        record = self.holder()
        if record is not None and record.get("token") == self.token:
            try:
                self.fs.delete_file(self.path)
            except FileNotFoundError:
                pass

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()

    def check(self) -> None:
        """Raise LockLost if another writer took the lock over (call before publishing)."""
        record = self.holder()
        if self.lost or record is None or record.get("token") != self.token:
            raise LockLost(f"{self.path}: taken over by {describe(record)} while this run computed")

    # -- the file ---------------------------------------------------------------------------------------------

    def _create(self) -> bool:
        text = json.dumps(self.record()).encode()
        if self.local:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(text)
            except OSError as e:  # a full disk: leave no empty lock behind for the next run to wait on
                os.remove(self.path)
                raise OSError(e.errno, f"{self.path}: cannot write the lock ({e.strerror or e})") from e
            return True
        self.fs.create_dir(self.path.rsplit("/", 1)[0], recursive=True)
        if self.holder() is not None:
            return False
        self._write(text)
        time.sleep(SETTLE_S)
        return (self.holder() or {}).get("token") == self.token

    def _write(self, text: bytes) -> None:
        if self.local:  # replace in one rename, so a reader never sees half a record
            tmp = f"{self.path}.{self.token}"
            with open(tmp, "wb") as f:
                f.write(text)
            os.replace(tmp, self.path)
        else:
            with self.fs.open_output_stream(self.path) as f:
                f.write(text)

    def _remove_stale(self, record: dict) -> None:
        if not self.local:
            if (self.holder() or {}).get("token") == record.get("token"):
                self.fs.delete_file(self.path)
            return
        aside = f"{self.path}.stale-{self.token}"
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:  # another taker moved it first
            return
        moved = self.parse(Path(aside).read_bytes(), lambda: os.stat(aside).st_mtime)  # a rename keeps the mtime
        if not self.is_stale(moved):
            try:  # it was a fresh lock taken meanwhile: put it back unless yet another one is there
                os.link(aside, self.path)
            except FileExistsError:
                pass
        os.remove(aside)

    def _start_heartbeat(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"lock-heartbeat:{self.path}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(max(0.05, self.timeout_s / 4)):
            record = self.holder()
            if record is None or record.get("token") != self.token:
                self.lost = True
                return
            self._write(json.dumps(dict(self.record())).encode())


def _unreadable(data: bytes, timeout_s: float) -> str | None:
    """Why a lock file's bytes are no usable record, or None when they are one."""
    try:
        record = json.loads(data)
    except ValueError:  # UnicodeDecodeError included
        return "empty" if not data else "not JSON (half-written?)"
    if not isinstance(record, dict):
        return f"a JSON {type(record).__name__}, not an object"
    beat = record.get("heartbeat")
    if not _finite(beat):
        return f"heartbeat {str(beat)[:40]!r} is not a number"
    if beat - time.time() > timeout_s:
        return f"heartbeat {beat - time.time():.0f} s in the future"
    return None


def _finite(value) -> bool:
    """A finite real number (no bool, no NaN or infinity, no integer too large for a float)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def describe(holder: dict | None) -> str:
    if not holder:
        return "nobody"
    age = time.time() - float(holder.get("heartbeat", 0))
    if holder.get("unreadable"):
        return f"an unreadable lock ({holder['unreadable']}; file written {age:.0f} s ago)"
    return (f"run {holder.get('run') or '?'} (host {holder.get('host')}, pid {holder.get('pid')}, "
            f"heartbeat {age:.0f} s ago)")


def stage_lock(store, stage: str, key: str, run_id: str, timeout_s: float = 120.0) -> FileLock:
    """The lock of one stage output in a Store."""
    return FileLock(store.fs, store.lock_path(stage, key), run_id, timeout_s)
