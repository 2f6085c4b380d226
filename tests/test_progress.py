"""A run a person can watch: progress events from the training loop and from stages (through the executor's queue,
from a stage's own Ray tasks too), throttled; the status line and `sqs status` from an event log; `--json` and
`--quiet`; Ray's own lines kept off the terminal."""

import functools
import io
import json
import os
import sys
import time

import pytest
from ray import cloudpickle

from sqs import progress as progress_module
from sqs.cli import main
from sqs.cli.common import ray_noise_into
from sqs.pipeline.cache import Store
from sqs.pipeline.events import EventLog, read_events
from sqs.pipeline.executor import run_pipeline
from sqs.pipeline.graph import load, resolve
from sqs.pipeline.lock import stage_lock
from sqs.pipeline.outputs import Output
from sqs.progress import Meter, Throttle, describe

# Toy stages travel to Ray workers by value: the workers cannot import this test module.
cloudpickle.register_pickle_by_value(sys.modules[__name__])


class Clock:
    """time.monotonic for sqs.progress, moved by hand."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(progress_module.time, "monotonic", c)
    return c


def test_the_throttle_passes_the_first_the_last_and_one_call_per_interval(clock):
    sent = []
    meter = Meter(30, Throttle(lambda **f: sent.append(f), every_s=10.0), unit="step", per_unit=4)
    for step in range(1, 31):  # one step a second
        meter.update(step, loss=1.0 / step)
        clock.now += 1.0
    assert [f["done"] for f in sent] == [1, 11, 21, 30]
    assert "eta_s" not in sent[0]  # no rate before a step has been timed
    last = sent[1]
    assert (last["total"], last["unit"], last["seconds_per_unit"], last["per_s"], last["eta_s"]) == (
        30, "step", 1.0, 4.0, 19.0)
    assert last["loss"] == pytest.approx(1 / 11)
    meter.update(30)  # a repeat of the final count (ingest's last poll, then its end) says nothing new
    assert len(sent) == 4


def test_a_failing_sink_never_fails_the_work(clock):
    def broken(**fields):
        raise ConnectionError("the driver is gone")

    Throttle(broken)(done=1, total=2)  # no exception


def test_progress_reads_as_a_person_says_it():
    assert describe({"done": 45, "total": 120, "unit": "step", "seconds_per_unit": 2.3, "eta_s": 172}) == \
        "45/120 2.3 s/step ETA 3m"
    assert describe({"done": 320, "total": 1000, "unit": "sample", "seconds_per_unit": 0.025, "eta_s": 17}) == \
        "320/1000 samples 40/s ETA 17s"
    assert describe({"done": 3, "total": 9, "unit": "step", "loss": 0.41234, "eta_s": 5000}) == \
        "3/9 loss 0.4123 ETA 1h23m"


def test_a_tiny_pretraining_run_reports_every_step_and_the_throttle_keeps_the_first_and_last(
        one_keyframe_dataset, tmp_path):
    from sqs.train.pretrain import train
    from sqs.train.pretrain_config import PretrainConfig

    cfg = PretrainConfig(preset="demo", steps=4, batch_size=1, warmup_steps=1, log_every=2, input_size=(64, 176),
                         model={"num_gaussians": 100, "embed_dims": 32, "ffn_dims": 64,
                                "pc_range": (-25, -25, -3, 25, 25, 5)},
                         loss={"render_size": (32, 88)}, preview_every=1000)  # fmt: skip
    every, throttled = [], []
    rare = Throttle(lambda **f: throttled.append(f), every_s=3600.0)
    summary = train(cfg, one_keyframe_dataset, tmp_path, progress=lambda **f: (every.append(f), rare(**f)))
    assert summary["step"] == 4
    assert [f["done"] for f in every] == [1, 2, 3, 4] and {f["total"] for f in every} == {4}
    assert all(f["unit"] == "step" for f in every)
    assert all(f["eta_s"] >= 0 and f["per_s"] > 0 and f["seconds_per_unit"] > 0 for f in every[1:])
    assert every[-1]["eta_s"] == 0
    assert every[1]["loss"] is not None  # the loss logged at step 2
    assert [f["done"] for f in throttled] == [1, 4]


def test_pretrain_fit_carries_the_report_into_its_ray_train_worker(ray_session, one_keyframe_dataset, tmp_path):
    from ray.train import FailureConfig, ScalingConfig
    from ray.util.queue import Queue

    from sqs.pipeline.executor import _Reports
    from sqs.train.pretrain import fit
    from sqs.train.pretrain_config import PretrainConfig

    cfg = PretrainConfig(preset="demo", steps=3, batch_size=1, warmup_steps=1, input_size=(64, 176),
                         model={"num_gaussians": 50, "embed_dims": 32, "ffn_dims": 64,
                                "pc_range": (-25, -25, -3, 25, 25, 5)},
                         loss={"render_size": (16, 44)}, preview_every=1000)  # fmt: skip
    queue = Queue(actor_options={"num_cpus": 0})
    report = Throttle(functools.partial(_Reports(queue, "pretrain", ""), "progress"), every_s=1e-9)
    fit(cfg, str(one_keyframe_dataset), tmp_path / "out", scaling_config=ScalingConfig(num_workers=1),
        failure_config=FailureConfig(controller_failure_limit=0), storage_path=str(tmp_path / "work"),
        progress=report)  # fmt: skip
    events = queue.get_nowait_batch(queue.qsize())
    queue.shutdown()
    assert [(e["node"], e["event"], e["done"], e["total"]) for e in events] == [
        ("pretrain", "progress", step, 3) for step in (1, 2, 3)]


# -- through the executor --------------------------------------------------------------------------------------


def count_on(report, start: int, n: int) -> None:
    for done in range(start, n + 1):
        report(done=done, total=n, unit="sample")


def counted(ctx, p: dict, **inputs: Output) -> dict:
    """Counts to p["n"], half in this task and half in a Ray task of its own (as ingest's shards and a Ray Train
    worker report: from another process, with the report pickled)."""
    import ray

    meter = Meter(p["n"], ctx.progress, unit="sample")
    for done in range(p["n"] // 2):
        meter.update(done + 1)
    ray.get(ray.remote(num_cpus=0)(count_on).remote(ctx.progress, p["n"] // 2 + 1, p["n"]))
    time.sleep(0.6)  # the driver polls every 0.5 s: the queue is drained before `finished`
    (ctx.out / "n.txt").write_text(str(p["n"]))
    return {"n": p["n"]}


STAGES = {"counted": counted}


def test_a_stage_and_its_own_tasks_report_progress_into_the_run_log(ray_session, tmp_path):
    graph = resolve({"name": "count", "stages": {"c": {"kind": "counted", "n": 6}}}, "count.toml", STAGES)
    store = Store.from_uri(str(tmp_path / "root"))
    shown = io.StringIO()
    result = run_pipeline(graph, store, stages=STAGES, stream=shown, progress_every_s=1e-9)
    events = read_events(result.events)
    done = [e["done"] for e in events if e["event"] == "progress"]
    assert done == [1, 2, 3, 4, 5, 6]
    assert all(e["node"] == "c" and e["total"] == 6 for e in events if e["event"] == "progress")
    assert "c 6/6 samples" in shown.getvalue()  # a plain line per progress event when not on a terminal


# -- the status line and `sqs status` --------------------------------------------------------------------------


def test_the_status_line_shows_each_running_stage_as_far_as_it_has_come(tmp_path):
    shown = io.StringIO()
    log = EventLog(tmp_path / "events.jsonl", "demo-1", ["ingest", "pretrain", "export"], shown, title="demo")
    log.emit("finished", "ingest")
    log.emit("started", "pretrain")
    log.emit("progress", "pretrain", done=45, total=120, unit="step", seconds_per_unit=2.3, eta_s=172)
    last = shown.getvalue().splitlines()[-1]
    assert last.endswith("1/3 done: ingest+ pretrain> export. | pretrain 45/120 2.3 s/step ETA 3m"), last
    log.emit("finished", "pretrain")
    assert "|" not in shown.getvalue().splitlines()[-1]  # finished: its progress goes from the line


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_on_a_terminal_the_status_line_is_redrawn_in_place_and_a_note_goes_above_it(tmp_path):
    shown = Terminal()
    log = EventLog(tmp_path / "events.jsonl", "demo-1", ["pretrain"], shown, title="demo")
    log.emit("started", "pretrain")
    log.emit("progress", "pretrain", done=1, total=4, unit="step")
    log.note("training curves: tensorboard --logdir runs/demo")
    text = shown.getvalue()
    assert text.count("\n") == 1 and text.count("\r\033[K") == 4  # three redraws and the note's own clearing
    last = text.rsplit("\r\033[K", 1)[1]
    assert last.startswith("demo ") and last.endswith("s 0/1 done: pretrain> | pretrain 1/4")  # no newline
    assert "\r\033[Ktraining curves: tensorboard --logdir runs/demo\n" in text


TOY_FILE = """name = "demo"
[stages.ingest]
kind = "counted"
n = 2
[stages.pretrain]
kind = "counted"
inputs = ["ingest"]
n = 120
"""


def test_status_shows_a_stage_in_progress_from_the_run_log_and_as_json(tmp_path, capsys):
    root = tmp_path / "root"
    (tmp_path / "demo.toml").write_text(TOY_FILE)
    path = str(tmp_path / "demo.toml")
    graph = load(path, [], STAGES, root=str(root))
    store = Store.from_uri(str(root))
    run_id = "demo-20261222-120000-abcd"
    node = graph.nodes["pretrain"]
    now = time.time()
    events = [{"t": now - 60, "run": run_id, "event": "run_started"},
              {"t": now - 50, "run": run_id, "event": "started", "node": "pretrain"},
              {"t": now - 12, "run": run_id, "event": "progress", "node": "pretrain", "done": 45, "total": 120,
               "unit": "step", "seconds_per_unit": 2.3, "eta_s": 172}]
    log_dir = store.local_run_dir(run_id)
    log_dir.mkdir(parents=True)
    (log_dir / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    lock = stage_lock(store, node.stage, node.key, run_id)
    lock.acquire()  # the run is computing it: a live heartbeat
    try:
        assert main(["status", path, "--root", str(root)], stages=STAGES) == 0
        line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("pretrain"))
        assert "running" in line and "45/120 2.3 s/step ETA 3m (12s ago)" in line, line
        assert main(["status", path, "--root", str(root), "--json"], stages=STAGES) == 0
        status = json.loads(capsys.readouterr().out)
        rows = {r["node"]: r for r in status["stages"]}
        assert status["run"] == run_id and status["root"] == store.uri
        assert rows["pretrain"]["state"] == "running" and rows["pretrain"]["progress"]["done"] == 45
        assert rows["ingest"]["state"] == "missing" and rows["ingest"]["progress"] is None
    finally:
        lock.release()
    assert main(["status", path, "--root", str(root), "--json"], stages=STAGES) == 0
    rows = {r["node"]: r for r in json.loads(capsys.readouterr().out)["stages"]}
    assert rows["pretrain"]["state"] == "missing"  # nobody holds its lock: a dead run's stage is not running


def test_run_json_writes_the_events_then_the_result_and_quiet_writes_nothing(ray_session, tmp_path, capsys):
    root = tmp_path / "root"
    (tmp_path / "demo.toml").write_text(TOY_FILE)
    path = str(tmp_path / "demo.toml")
    assert main(["run", path, "--root", str(root), "--json", "--progress-every", "0.001"], stages=STAGES) == 0
    out, err = capsys.readouterr()
    lines = [json.loads(line) for line in out.splitlines()]
    assert [e["event"] for e in lines[:1]] == ["run_started"] and lines[-2]["event"] == "run_finished"
    assert {e["node"] for e in lines if e.get("event") == "progress"} == {"ingest", "pretrain"}
    assert sorted(lines[-1]["computed"]) == ["ingest", "pretrain"] and lines[-1]["cached"] == []
    assert "events.jsonl" in lines[-1]["events"] and err == ""
    assert main(["run", path, "--root", str(root), "--quiet"], stages=STAGES) == 0
    assert capsys.readouterr() == ("", "")


def test_rays_own_lines_go_to_the_run_log_not_the_terminal(tmp_path, capsys):
    from ray._private.worker import print_to_stdstream

    warning = ("WARNING: 8 PYTHON worker processes have been started on node: abc with address: 127.0.0.1, which "
               "is 4x the maximum expected startup concurrency (2).")
    ray_log = tmp_path / "logs" / "ray.log"
    with ray_noise_into(ray_log):
        print("demo 3s 0/2 done: a> b.")
        print_to_stdstream({"lines": [warning], "pid": "raylet", "is_err": False}, ignore_prefix=False)
        sys.stderr.write("\r\033[Kdemo 4s 1/2 done")  # a redrawn line, no newline: shown at once
        import logging

        logging.getLogger("ray").warning("a note from Ray itself")
        print("(not Ray) a line of ours in brackets")
    out, err = capsys.readouterr()
    assert "worker processes" not in out + err and "a note from Ray" not in out + err
    assert "demo 3s 0/2 done" in out and "(not Ray) a line of ours" in out and "demo 4s 1/2 done" in err
    assert "(raylet) WARNING: 8 PYTHON worker processes" in ray_log.read_text()
    assert "a note from Ray itself" in ray_log.read_text()
    assert os.path.getsize(ray_log) > 0
