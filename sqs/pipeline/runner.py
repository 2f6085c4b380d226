"""Run one stage here and now: take its key's lock, build its context and inputs, call its function, publish
its output with a manifest, release the lock.

The Ray executor calls this inside a stage's task; `sqs stage` calls it in the command's own process. When the
lock was held by another run, the output that run published is used instead of computing it again (if it
verifies and was computed from the same input builds).
"""

import contextlib
import logging
import shutil
import socket
import sys
import time
import traceback
from pathlib import Path

from sqs.pipeline.cache import Store, package_versions
from sqs.pipeline.context import StageContext
from sqs.pipeline.lock import describe, stage_lock
from sqs.pipeline.resources import current_node
from sqs.pipeline.signature import arguments, params_type
from sqs.pipeline.verify import quick_problems

LOCK_TIMEOUT_S = 120.0


def reusable(store: Store, manifest: dict | None, input_builds: dict) -> bool:
    """Whether a published output may be served: its files pass the quick check and it was computed from the
    input builds given (name -> build id)."""
    if manifest is None or manifest.get("input_builds", {}) != input_builds:
        return False
    return not quick_problems(store.fs, store.path(manifest["stage"], manifest["key"]), manifest)


def run_stage(node, fn, store: Store, inputs: dict, card=None, card_path: str = "", run_id: str = "",
              report=None, reuse: bool = True, lock_timeout_s: float = LOCK_TIMEOUT_S, progress=None) -> dict:
    """Run `fn` for `node` (a graph.Node) on upstream manifests `inputs` and publish the result; return the new
    manifest (or, when `reuse` and another run published a fitting one while this waited for the lock, that).

    The stage's stdout, stderr and `sqs.*` log records go to `<root>/_runs/<run_id>/logs/<node>.log`, its
    traceback too if it fails; a failure re-raises the stage's own exception and leaves nothing published.
    `report(event, **fields)` is told `waiting` (holder: who holds the lock) and `started` (the executor's
    progress); `progress(**fields)` is the stage's `ctx.progress` (throttled, picklable: sqs/progress.py).
    """
    report = report or (lambda event, **fields: None)
    builds = {name: m["build"] for name, m in inputs.items()}
    lock = stage_lock(store, node.stage, node.key, run_id, lock_timeout_s)
    lock.acquire(on_wait=lambda h: report("waiting", holder=describe(h), holder_run=h.get("run", "")))
    try:
        done = store.published(node.stage, node.key)
        if reuse and reusable(store, done, builds):
            return done
        return _compute(node, fn, store, inputs, builds, card, card_path, run_id, report, lock, progress)
    finally:
        lock.release()


def _compute(node, fn, store, inputs, builds, card, card_path, run_id, report, lock, progress) -> dict:
    started = time.time()
    report("started", started=started)
    log_path = store.local_run_dir(run_id) / "logs" / f"{node.id}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    out = store.begin(node.stage, node.key)
    try:
        with _captured(log_path) as log:
            log.info("stage %s (kind %s, key %s) on %s; params %s", node.id, node.kind, node.key,
                     socket.gethostname(), node.params)
            ctx = StageContext(node=node, out=out, input_builds=builds, store=store, card=card,
                               card_path=card_path, log=logging.getLogger(f"sqs.stage.{node.stage}"), run_id=run_id,
                               progress=progress)
            cls = params_type(fn)
            try:
                metrics = fn(ctx, cls(**node.params) if cls else dict(node.params), **arguments(fn, inputs, store))
            except BaseException:
                log.error("stage %s failed:\n%s", node.id, traceback.format_exc())
                raise
            if metrics is None:
                metrics = {}
            if not isinstance(metrics, dict):
                raise TypeError(f"stage {node.id}: {fn.__name__} returned {type(metrics).__name__}, "
                                "expected a dict of metrics (or None)")
            finished = time.time()
            log.info("stage %s finished in %.1f s", node.id, finished - started)
        manifest = {
            "stage": node.stage, "node": node.id, "kind": node.kind, "key": node.key, "variant": node.variant,
            "params": node.params, "inputs": {name: m["key"] for name, m in inputs.items()},
            "input_builds": builds, "code": node.code, "data": node.data,
            "metrics": metrics, "run": run_id, "host": socket.gethostname(), "ray_node": current_node(),
            "versions": package_versions(),
            "timings": {"started": started, "finished": finished, "seconds": round(finished - started, 3)},
        }
        lock.check()  # taken over meanwhile (a heartbeat that looked stale): the new holder publishes
        return store.publish(out, manifest)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    finally:
        if not store.is_local:
            store.upload(log_path, store.run_path(run_id, "logs", log_path.name))


@contextlib.contextmanager
def _captured(log_path: Path):
    """Copy stdout, stderr and the `sqs` loggers into `log_path` for the duration of one stage."""
    with open(log_path, "a", buffering=1) as f:
        handler = logging.StreamHandler(_Tee(sys.stderr, f))
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger("sqs")
        level = root.level
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        saved = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = _Tee(sys.stdout, f), _Tee(sys.stderr, f)
        try:
            yield logging.getLogger("sqs.pipeline")
        finally:
            sys.stdout, sys.stderr = saved
            root.removeHandler(handler)
            root.setLevel(level)


class _Tee:
    """A text stream that writes to the original stream and to the stage's log file."""

    def __init__(self, stream, file):
        self.stream, self.file = stream, file

    def write(self, text):
        if not self.file.closed:  # a thread of the stage may still print after the stage has returned
            self.file.write(text)
        return self.stream.write(text)

    def flush(self):
        if not self.file.closed:
            self.file.flush()
        self.stream.flush()

    def isatty(self):
        return False  # keeps progress bars from drawing carriage-return animations into the log

    def __getattr__(self, name):  # fileno, encoding, ...: the original stream's
        return getattr(self.stream, name)
