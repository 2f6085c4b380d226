"""One writer per output: a lock file per stage key, with a heartbeat, in the run root.

`<root>/<stage>/<key>.lock` is a small JSON file, `{"run", "host", "pid", "token", "heartbeat"}` (heartbeat in
unix seconds). A run takes it before computing the output and releases it after publishing; a thread rewrites
the heartbeat every `timeout_s / 4` seconds while it is held. Another run that wants the key waits, saying who
holds it, and then finds the output published (a cache hit) or computes it itself. A lock whose heartbeat is
older than `timeout_s` (a killed run) is taken over. Temporary folders of a key (`.tmp-<key>-*`, the key's work
folder) are touched only by the lock's holder, so a run never deletes what another live run is writing.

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


class FileLock:
    """A lock file at `path` in `fs` (local, or any pyarrow filesystem)."""

    def __init__(self, fs: pafs.FileSystem, path: str, run_id: str = "", timeout_s: float = 120.0):
        self.fs, self.path, self.run_id, self.timeout_s = fs, path, run_id, timeout_s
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
        """The lock file's record, or None when nobody holds it."""
        try:
            with self.fs.open_input_stream(self.path) as f:
                return json.loads(f.read() or b"null")
        except FileNotFoundError:
            return None
        except ValueError:  # a half-written record: a taker is writing it right now
            return {"run": "?", "host": "?", "pid": 0, "token": "", "heartbeat": time.time()}

    def is_stale(self, record: dict) -> bool:
        return time.time() - float(record.get("heartbeat", 0)) > self.timeout_s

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
            with os.fdopen(fd, "wb") as f:
                f.write(text)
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
        try:
            moved = json.loads(Path(aside).read_text() or "null") or {}
        except ValueError:
            moved = {}
        if moved.get("token") != record.get("token") and not self.is_stale(moved):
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


def describe(holder: dict | None) -> str:
    if not holder:
        return "nobody"
    age = time.time() - float(holder.get("heartbeat", 0))
    return (f"run {holder.get('run') or '?'} (host {holder.get('host')}, pid {holder.get('pid')}, "
            f"heartbeat {age:.0f} s ago)")


def stage_lock(store, stage: str, key: str, run_id: str, timeout_s: float = 120.0) -> FileLock:
    """The lock of one stage output in a Store."""
    return FileLock(store.fs, store.lock_path(stage, key), run_id, timeout_s)
