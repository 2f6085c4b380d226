"""Run one stage here and now: build its context, call its function, publish its output with a manifest.

The Ray executor calls this inside a stage's task; `sqs stage` calls it in the command's own process.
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
from sqs.pipeline.graph import Node, params_type


def run_stage(node: Node, fn, store: Store, inputs: dict, card=None, card_path: str = "", run_id: str = "",
              on_start=None) -> dict:
    """Run `fn` for `node` on upstream manifests `inputs` and publish the result; return the new manifest.

    The stage's stdout, stderr and `sqs.*` log records go to `<root>/_runs/<run_id>/logs/<node>.log`, its
    traceback too if it fails; a failure re-raises the stage's own exception and leaves nothing published.
    `on_start(unix_time)` is told when the stage begins (the executor's progress).
    """
    started = time.time()
    if on_start:
        on_start(started)
    log_path = store.local_run_dir(run_id) / "logs" / f"{node.id}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    out = store.begin(node.stage, node.key)
    try:
        with _captured(log_path) as log:
            log.info("stage %s (kind %s, key %s) on %s; params %s", node.id, node.kind, node.key,
                     socket.gethostname(), node.params)
            ctx = StageContext(node=node, out=out, inputs=inputs, store=store, card=card, card_path=card_path,
                               log=logging.getLogger(f"sqs.stage.{node.stage}"), run_id=run_id)
            cls = params_type(fn)
            try:
                metrics = fn(ctx, cls(**node.params) if cls else dict(node.params))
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
            "metrics": metrics, "run": run_id, "host": socket.gethostname(), "versions": package_versions(),
            "timings": {"started": started, "finished": finished, "seconds": round(finished - started, 3)},
        }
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
