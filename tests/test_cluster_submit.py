"""Job submission for real: `ray start --head` on loopback ports with token auth (Ray 2.61's default), its own
temp dir and a token of its own, then `cluster/submit.sh` as a user runs it, read back from outside the job.

The head is stopped by signalling its own `ray start --block` process (and, should anything outlive it, the
processes whose command line names this test's temp dir); never `ray stop`, which stops every Ray on the
machine."""

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBMIT = REPO / "cluster" / "submit.sh"
SMALL = ["--only", "ingest", "--set", "synth.image_size=[45,80]", "--set", "ingest.image_size=[32,88]"]

pytestmark = pytest.mark.cluster


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def ours(marker: str) -> list[int]:
    """Process ids whose command line names `marker` (this test's temp dir)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and marker in (proc / "cmdline").read_bytes().decode(errors="replace"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return [p for p in pids if p != os.getpid()]


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """A one-node Ray cluster with token auth; yields (dashboard URL, environment holding its token)."""
    tmp = tmp_path_factory.mktemp("submit")
    temp_dir = tempfile.mkdtemp(prefix="sqsj-", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    token = tmp / "token"
    token.write_text(secrets.token_hex(32))
    gcs, dash, manager, objects, client, agent, agent_grpc, runtime_env, metrics, workers = free_ports(10)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("RAY_ADDRESS", "RAY_API_SERVER", "RAY_AUTH", "PYTHONPATH", "SQS_"))}
    # RAY_raylet_start_wait_time_s: on a loaded machine the raylet can take longer than Ray's default 60 s to
    # register, and `ray start` then gives up.
    env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0",
               RAY_raylet_start_wait_time_s="180",
               PATH=os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")]))
    log = open(tmp / "head.log", "w")
    ray_cli = str(Path(sys.executable).parent / "ray")
    proc = subprocess.Popen(
        [ray_cli, "start", "--head", "--block", f"--temp-dir={temp_dir}", "--node-ip-address=127.0.0.1",
         f"--port={gcs}", "--dashboard-host=127.0.0.1", f"--dashboard-port={dash}", f"--node-manager-port={manager}",
         f"--object-manager-port={objects}", f"--ray-client-server-port={client}",
         f"--dashboard-agent-listen-port={agent}", f"--dashboard-agent-grpc-port={agent_grpc}",
         f"--runtime-env-agent-port={runtime_env}", f"--metrics-export-port={metrics}",
         f"--min-worker-port={workers}", f"--max-worker-port={workers + 30}", "--num-cpus=2",
         "--disable-usage-stats"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp)
    url = f"http://127.0.0.1:{dash}"
    try:
        _wait_for_dashboard(url, proc, tmp / "head.log")
        _wait_for_the_node(url, env)
        yield url, env, tmp
    finally:
        proc.send_signal(signal.SIGTERM)  # `ray start --block` stops the processes it started
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        deadline = time.time() + 20
        while ours(temp_dir) and time.time() < deadline:
            time.sleep(0.5)
        for pid in ours(temp_dir):
            os.kill(pid, signal.SIGKILL)
        log.close()
        shutil.rmtree(temp_dir, ignore_errors=True)


def _wait_for_dashboard(url: str, proc, log: Path, timeout: float = 180) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            urllib.request.urlopen(f"{url}/api/version", timeout=2)
            return
        except urllib.error.HTTPError:  # it answers (401/403 without the token): it is up
            return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"no dashboard at {url} after {timeout} s:\n{log.read_text()[-3000:]}")


def _wait_for_the_node(url: str, env: dict, timeout: float = 120) -> None:
    """The dashboard answers before the head's node is registered in it."""
    probe = ("import sys; from ray.util.state import list_nodes; "
             "sys.exit(0 if any(n.state == 'ALIVE' for n in list_nodes(address=sys.argv[1])) else 1)")
    deadline = time.time() + timeout
    while subprocess.run([sys.executable, "-c", probe, url], env=env, capture_output=True).returncode != 0:
        assert time.time() < deadline, f"no live node at {url} after {timeout} s"
        time.sleep(1)


def submit(env, url, *args, extra_env=None, timeout=400):
    full = dict(env, **(extra_env or {}))
    return subprocess.run(["bash", str(SUBMIT), "--address", url, *args], env=full, capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_submit_runs_the_smoke_pipeline_as_a_job_and_its_outputs_read_back_from_outside(head):
    url, env, tmp = head
    root = tmp / "runs"  # on this machine, which is the whole cluster: the "shared" root
    done = submit(env, url, str(REPO / "pipelines" / "smoke.toml"), "--root", str(root), *SMALL)
    (tmp / "job.out").write_text(done.stdout + done.stderr)  # kept with pytest's temporary folders
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "smoke: fits the live nodes of" in done.stdout
    assert f"smoke: 2 stage(s) computed, 0 cached; outputs in {root}" in done.stdout  # the driver's last line
    assert "succeeded" in done.stdout + done.stderr

    from sqs.pipeline.events import read_events

    (log,) = (root / "_runs").glob("smoke-*/events.jsonl")
    events = read_events(log)
    assert [e["event"] for e in events][-1] == "run_finished"
    finished = {e["node"]: e for e in events if e["event"] == "finished"}
    assert set(finished) == {"synth", "ingest"} and all(e["ray_node"] for e in finished.values())  # shipped code
    assert sum(finished["ingest"]["task_nodes"].values()) == 1  # the smoke pipeline's one shard of two samples
    (dataset,) = (root / "ingest").glob("*/dataset")
    assert (dataset / "samples.parquet").is_file() and (dataset.parent / "manifest.json").is_file()

    status = subprocess.run([sys.executable, "-m", "sqs.cli", "status", str(REPO / "pipelines" / "smoke.toml"),
                             "--root", str(root), *SMALL[2:]], capture_output=True, text=True, cwd=REPO,
                            env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=120)
    assert status.returncode == 0, status.stderr
    rows = {line.split()[0]: line.split()[1] for line in status.stdout.splitlines()[2:]}
    assert rows["synth"] == rows["ingest"] == "done" and rows["pretrain"] == "missing"
    assert run_id_of(log) in status.stdout


def run_id_of(events_log: Path) -> str:
    return events_log.parent.name


def test_submit_refuses_a_wrong_token_with_the_message_it_promises(head):
    url, env, _ = head
    done = submit(env, url, str(REPO / "pipelines" / "smoke.toml"), "--root", "/tmp/never", *SMALL,
                  extra_env={"RAY_AUTH_TOKEN": secrets.token_hex(32)}, timeout=120)
    assert done.returncode == 3, done.stderr
    assert f"submit.sh: the cluster at {url} refused the auth token; run 'ray get-auth-token' on its head" \
        in done.stderr
    assert "Job submission server address" not in done.stdout  # nothing was submitted


def test_submit_names_what_the_cluster_lacks_and_does_not_submit(head):
    url, env, _ = head
    done = submit(env, url, str(REPO / "pipelines" / "smoke.toml"), "--root", "/tmp/never",
                  "--set", "pretrain.train.use_gpu=true", "--set", "pretrain.train.num_workers=3", timeout=120)
    assert done.returncode == 4, done.stdout + done.stderr
    assert "pretrain: 3 x {CPU 1, GPU 1} (Ray Train workers): room for 0; the cluster has CPU 2, GPU 0" in done.stderr
    assert "submit.sh: not submitted: the cluster lacks what the pipeline asks" in done.stderr
