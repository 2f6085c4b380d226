"""Run a stage graph on Ray: one task per stage to compute, ObjectRefs to manifests as the edges.

The driver decides from the cache what must run, submits the stages that must run with their inputs' ObjectRefs
as arguments, and lets Ray order them: a stage starts when its inputs' manifests exist, and independent branches
run side by side as far as resources allow. Training stages are submitted only as far as the cluster can run
their workers (admission.py); the stages downstream of one wait with it. A failing stage fails its dependants
without running them; every other stage still finishes and is cached, so the rerun computes only the failed
stage and what depends on it.

Two runs on one root may overlap: each stage takes its key's lock before computing (lock.py), so the second run
waits (a `waiting` event names the holder) and then serves the first run's output as `cached`. SIGTERM is
turned into the same interruption as Ctrl-C by the command line (sqs/cli/run.py): queued and running stages are
cancelled, `run_interrupted` is logged and the event log is uploaded.

Progress: a stage reports how far it has come through `ctx.progress` (sqs/progress.py), which puts `progress`
events on the same queue actor as `started`. An actor, not a file the driver tails: a stage's Ray Train rank 0
and its own tasks run on any node, where the driver's files are not, and the queue already carries the stage
task's reports; the throttle runs where the report is made, so a few events a minute cross the network. With a
remote root the driver uploads events.jsonl at most once per throttle interval, so `sqs status` elsewhere sees
the run's progress as it goes.
"""

import functools
import importlib.util
import time
import uuid
from dataclasses import dataclass

import ray
from ray.util.queue import Queue
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from sqs.pipeline.admission import Admission
from sqs.pipeline.cache import Store
from sqs.pipeline.events import EventFile, EventLog
from sqs.pipeline.graph import Graph
from sqs.pipeline.lock import check_timeout
from sqs.pipeline.resources import current_node, worker_resource_in_use
from sqs.pipeline.runner import LOCK_TIMEOUT_S, reusable, run_stage
from sqs.progress import EVERY_S, Throttle


@dataclass
class RunResult:
    run_id: str
    manifests: dict  # node id -> manifest, for every node the run needed
    states: dict  # node id -> "cached" | "finished"
    events: str  # the event log, in the run root (a local path, or a URI such as s3://bucket/runs/_runs/...)


class StageFailed(RuntimeError):
    """One or more stages raised; `errors` maps each failed node to its original exception (or Ray's error)."""

    def __init__(self, errors: dict, logs: dict, run_id: str):
        self.errors, self.logs, self.run_id = errors, logs, run_id
        super().__init__("; ".join(f"stage {n} failed: {describe(e)} (log: {logs[n]})" for n, e in errors.items()))


def describe(error: BaseException) -> str:
    """One line: the error's type and message. A Ray task's error says its cause (the remote traceback, which Ray
    puts in the message, is in the stage's log); a message of several lines keeps its first and says so."""
    cause = getattr(error, "cause", None)  # ray.exceptions.RayTaskError
    if isinstance(cause, BaseException) and cause is not error:
        return describe(cause)
    lines = [line for line in str(error).splitlines() if line.strip()]
    more = f" (+{len(lines) - 1} lines in the log)" if len(lines) > 1 else ""
    text = f"{type(error).__name__}: {lines[0] if lines else ''}"
    return (text if len(text) <= 1000 else f"{text[:1000]}...") + more


def new_run_id(name: str) -> str:
    return f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:4]}"


def plan(graph: Graph, store: Store, only=(), force=()) -> dict:
    """node id -> its manifest if it is a cache hit, None if it must run; in dependency order.

    A cache hit is a published output of the node's key whose files pass the manifest's list and sizes and whose
    inputs are hits with the very builds it was computed from (so an input recomputed under the same key makes
    it run again). `only` names the stages wanted (default: all); a stage that must run needs its inputs, a
    cache hit needs nothing. `force` names stages to recompute, with everything downstream of them.
    """
    wanted = graph.select(only) if only else list(graph.nodes)
    forced = set(graph.select(force))
    forced |= graph.descendants(forced)
    hits = {}
    for node in graph.nodes.values():  # dependency order: every input is decided first
        manifest = None if node.id in forced else store.published(node.stage, node.key)
        ups = {name: hits[up] for name, up in node.inputs.items()}
        if manifest is not None and (None in ups.values() or not reusable(
                store, manifest, {name: m["build"] for name, m in ups.items()})):
            manifest = None
        hits[node.id] = manifest
    needed, steps = set(wanted), {}
    for node in reversed(graph.nodes.values()):
        if node.id in needed:
            steps[node.id] = hits[node.id]
            if steps[node.id] is None:
                needed.update(node.inputs.values())
    return {n: steps[n] for n in graph.nodes if n in steps}


def run_pipeline(graph: Graph, store: Store | None = None, *, stages=None, only=(), force=(),
                 stream=None, lock_timeout_s: float = LOCK_TIMEOUT_S, progress_every_s: float = EVERY_S,
                 display: str = "line", run_id: str | None = None) -> RunResult:
    """Run what `only`/`force` and the cache say must run; raise StageFailed naming every stage that failed.
    `stages` defaults to the graph's own (those it was resolved with); a stage lock whose heartbeat is older
    than `lock_timeout_s` is taken over. Each stage reports its progress at most every `progress_every_s`;
    `display` is how the run is shown on `stream` (events.EventLog: line, json, quiet)."""
    check_timeout(lock_timeout_s, "lock_timeout_s")  # here, not in every stage task, so a bad one fails once
    stages = stages or graph.stages
    store = store or Store.from_uri(graph.root)
    steps = plan(graph, store, only, force)
    forced = set(graph.select(force)) if force else set()
    forced |= graph.descendants(forced)
    log = _open_log(graph, store, steps, stream, display, run_id, only=list(only), force=list(force))
    run_id = log.run_id
    # Stage tasks report "started" through a queue actor (no CPU); a run of cache hits needs none. It lives on
    # the driver's node, so that losing a worker node does not take the run's progress reports along.
    queue = Queue(actor_options={"num_cpus": 0, "scheduling_strategy": NodeAffinitySchedulingStrategy(
        current_node(), soft=True)}) if None in steps.values() else None
    worker = worker_resource_in_use(ray.cluster_resources()) if queue is not None else ""
    refs, manifests, states, waiting, pending = {}, {}, {}, [], {}
    for node_id, manifest in steps.items():
        if manifest is not None:
            refs[node_id] = manifests[node_id] = manifest  # a plain value: Ray passes it through
            states[node_id] = "cached"
            _log_cached(log, graph.nodes[node_id], manifest)
        else:
            waiting.append(node_id)
    admission = Admission()

    def submit_ready() -> None:
        """Submit, in graph order, each waiting stage whose inputs are submitted (a training stage: when the
        cluster holds its workers beside those already admitted, admission.py; the cluster's resources are read
        at most once per pass)."""
        capacity = functools.cache(ray.cluster_resources)
        for node_id in list(waiting):
            node = graph.nodes[node_id]
            if any(up not in refs for up in node.inputs.values()):
                continue
            if node.train is not None and not admission.admit(node_id, node.train, capacity):
                continue
            waiting.remove(node_id)
            options = node.resources.task_options(node.train is not None, worker)
            task = _stage_task.options(name=f"sqs:{node_id}", **options)
            refs[node_id] = task.remote(node, stages[node.kind], store, graph.card, graph.card_path, run_id, queue,
                                        node.id not in forced, lock_timeout_s, progress_every_s, list(node.inputs),
                                        *[refs[up] for up in node.inputs.values()])
            pending[refs[node_id]] = node_id

    submit_ready()
    log.show()
    order = list(graph.nodes)
    errors = {}
    watch = _Watch(store, log, progress_every_s)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.5)
            for ref in ready:
                admission.release(pending[ref])
            try:
                reports = _drain(queue)
            except ray.exceptions.RayActorError:  # lost with a node: later `started` events go unreported
                reports, queue = [], None
            news = [(e.pop("t"), e.pop("event"), e.pop("node"), e) for e in reports]
            for ref in sorted(ready, key=lambda r: order.index(pending[r])):  # upstream before downstream
                node = graph.nodes[pending.pop(ref)]
                try:
                    manifest = ray.get(ref)
                except ray.exceptions.RayError as e:
                    upstream = [u for u in node.inputs.values() if u in errors or states.get(u) == "skipped"]
                    if upstream:
                        states[node.id] = "skipped"
                        news.append((time.time(), "skipped", node.id, {"because": upstream}))
                    else:
                        errors[node.id] = _original(e)
                        news.append((time.time(), "failed", node.id, {
                            "key": node.key, "error": describe(errors[node.id]),
                            "log": store.run_path(run_id, "logs", f"{node.id}.log")}))
                    continue
                manifests[node.id] = manifest
                if manifest["run"] != run_id:  # another run computed it while this one waited for the lock
                    states[node.id] = "cached"
                    news.append((time.time(), "cached", node.id, {
                        "key": node.key, "seconds": manifest["timings"]["seconds"], "from_run": manifest["run"]}))
                    continue
                states[node.id] = "finished"
                news.append((manifest["timings"]["finished"], "finished", node.id, _finished(node, manifest)))
            for _, event, node_id, fields in sorted(news, key=lambda n: n[0]):  # in the order they happened
                log.emit(event, node_id, **fields)
                watch.saw(event, fields)
            watch.upload()
            submit_ready()
    except BaseException:  # Ctrl-C, or the driver itself failing: stop the stages still queued or running
        for ref in pending:
            ray.cancel(ref)
        log.emit("run_interrupted", pending=list(pending.values()) + waiting)
        raise
    else:
        if errors:
            log.emit("run_failed", failed=list(errors))
        else:
            log.emit("run_finished", seconds=round(time.time() - log.t0, 3))
    finally:
        log.show(final=True)
        if queue is not None:
            queue.shutdown()
        store.upload(log.path, store.run_path(run_id, "events.jsonl"))
    if errors:
        raise StageFailed(errors, {n: store.run_path(run_id, "logs", f"{n}.log") for n in errors}, run_id)
    return RunResult(run_id, manifests, states, store.address(store.run_path(run_id, "events.jsonl")))


def run_local(graph: Graph, target: str, store: Store | None = None, *, stages=None, stream=None,
              lock_timeout_s: float = LOCK_TIMEOUT_S, progress_every_s: float = EVERY_S) -> dict:
    """Run one stage in this process, without a Ray task for it, on its cached inputs (computing, here too,
    any input that is missing). The stage always runs; what it publishes replaces a cached output of the same
    key. Returns its manifest; raises StageFailed naming the stage that failed."""
    stages = stages or graph.stages
    store = store or Store.from_uri(graph.root)
    steps = plan(graph, store, only=[target], force=[target])
    log = _open_log(graph, store, steps, stream, "line", None, only=[target], local=True)
    run_id = log.run_id
    manifests = {}
    try:
        for node_id, manifest in steps.items():
            node = graph.nodes[node_id]
            if manifest is not None:
                manifests[node_id] = manifest
                _log_cached(log, node, manifest)
                continue
            inputs = {name: manifests[up] for name, up in node.inputs.items()}
            try:
                manifests[node_id] = run_stage(
                    node, stages[node.kind], store, inputs, graph.card, graph.card_path, run_id,
                    lambda event, **fields: log.emit(event, node_id, **fields), reuse=node_id != target,
                    lock_timeout_s=lock_timeout_s, progress=Throttle(
                        functools.partial(EventFile(log.path, run_id, node_id), "progress"), progress_every_s))
            except Exception as e:
                log_path = store.run_path(run_id, "logs", f"{node_id}.log")
                log.emit("failed", node_id, key=node.key, error=describe(e), log=log_path)
                log.emit("run_failed", failed=[node_id])
                raise StageFailed({node_id: e}, {node_id: log_path}, run_id) from e
            if manifests[node_id]["run"] != run_id:  # another run published it while this one waited
                _log_cached(log, node, manifests[node_id])
                continue
            log.emit("finished", node_id, **_finished(node, manifests[node_id]))
        log.emit("run_finished", seconds=round(time.time() - log.t0, 3))
    finally:
        log.show(final=True)
        store.upload(log.path, store.run_path(run_id, "events.jsonl"))
    return manifests[target]


@ray.remote
def _stage_task(node, fn, store, card, card_path, run_id, queue, reuse, lock_timeout_s, progress_every_s, names,
                *upstream):
    """One stage as a Ray task: its upstream manifests arrive resolved from their ObjectRefs."""
    report = _Reports(queue, node.id, current_node())
    progress = Throttle(functools.partial(report, "progress"), progress_every_s)
    return run_stage(node, fn, store, dict(zip(names, upstream)), card, card_path, run_id, report, reuse,
                     lock_timeout_s, progress)


class _Reports:
    """A stage's `report(event, **fields)` onto the run's queue actor. A plain object holding the actor's
    handle, so it pickles into the stage's Ray Train workers and tasks and reaches the driver from any node."""

    def __init__(self, queue: Queue, node_id: str, ray_node: str):
        self.queue, self.node_id, self.ray_node = queue, node_id, ray_node

    def __call__(self, event: str, **fields) -> None:
        try:
            self.queue.put_nowait({"node": self.node_id, "event": event, "t": fields.get("started", time.time()),
                                   "ray_node": self.ray_node, **fields})
        except Exception:  # noqa: BLE001 - progress reporting must never fail a stage
            pass


class _Watch:
    """What the driver does for the person watching besides the progress line: the TensorBoard command once,
    when the first training stage reports its first step (a training loop counts steps), and, with a remote root, events.jsonl uploaded at most every
    `every_s` while progress comes in (so `sqs status` on another machine sees it)."""

    def __init__(self, store: Store, log: EventLog, every_s: float):
        self.store, self.log, self.every_s = store, log, every_s
        self.told_board, self.unsent, self.sent = False, False, time.monotonic()

    def saw(self, event: str, fields: dict) -> None:
        self.unsent = True
        if event == "progress" and fields.get("unit") == "step" and not self.told_board:
            self.told_board = True
            if importlib.util.find_spec("tensorboard") is not None:
                self.log.note(f"training curves: tensorboard --logdir {self.store.uri}")

    def upload(self) -> None:
        if self.store.is_local or not self.unsent or time.monotonic() - self.sent < self.every_s:
            return
        self.unsent, self.sent = False, time.monotonic()
        try:
            self.store.upload(self.log.path, self.store.run_path(self.log.run_id, "events.jsonl"))
        except OSError:  # a store that is briefly unreachable: the next upload (or the last) catches up
            pass


def _open_log(graph: Graph, store: Store, steps: dict, stream, display: str, run_id: str | None,
              **fields) -> EventLog:
    run_id = run_id or new_run_id(graph.name)
    log = EventLog(store.local_run_dir(run_id) / "events.jsonl", run_id, steps, stream, title=graph.name,
                   display=display)
    log.emit("run_started", pipeline=graph.path, root=store.uri, **fields)
    return log


def _log_cached(log: EventLog, node, manifest: dict) -> None:
    log.emit("cached", node.id, key=node.key, seconds=manifest["timings"]["seconds"], from_run=manifest["run"])


def _finished(node, manifest: dict) -> dict:
    """The fields of a `finished` event: where the stage ran (`ray_node`), and where its own tasks ran
    (`task_nodes`, Ray node id -> tasks, for stages that fan out and report it in their metrics: ingest)."""
    fields = {"key": node.key, "build": manifest["build"], "ray_node": manifest.get("ray_node", ""),
              **manifest["timings"]}
    if isinstance(manifest.get("metrics", {}).get("task_nodes"), dict):
        fields["task_nodes"] = manifest["metrics"]["task_nodes"]
    return fields


def _drain(queue: Queue | None) -> list:
    """The `started` and `waiting` reports the stage tasks have sent since the last call."""
    if queue is None:
        return []
    n = queue.qsize()
    return queue.get_nowait_batch(n) if n else []


def _original(error: ray.exceptions.RayError) -> BaseException:
    """The exception the stage itself raised, when Ray carried one; else Ray's own error (a crashed worker...)."""
    cause = getattr(error, "cause", None)
    return cause if isinstance(cause, BaseException) else error
