"""An object-store run root for real: moto's S3 server on 127.0.0.1 (started and stopped here), the smoke
pipeline's synth and ingest with `--root s3://bucket/runs` and a local SQS_SCRATCH, read back through the
bucket: the outputs are there, each folder's manifest.json was the last object written (the server's request
log gives the order), a rerun is all cache hits, `sqs status` reads the remote root, and `sqs ingest --out
s3://...` writes into the store."""

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "pipelines" / "smoke.toml"
SMALL = ["--set", "synth.image_size=[45,80]", "--set", "ingest.image_size=[32,88]"]

pytestmark = pytest.mark.cluster


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server with an empty bucket `bucket`; yields (environment for the commands, its request log)."""
    boto3 = pytest.importorskip("boto3")
    pytest.importorskip("moto")
    tmp = tmp_path_factory.mktemp("s3")
    port = free_port()
    log = open(tmp / "requests.log", "w")
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=log, stderr=subprocess.STDOUT)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "RAY_ADDRESS"))}
    env.update(AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}", AWS_ACCESS_KEY_ID="testing",
               AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1", AWS_EC2_METADATA_DISABLED="true",
               SQS_SCRATCH=str(tmp / "scratch"), PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]))
    try:
        client = boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"], aws_access_key_id="testing",
                              aws_secret_access_key="testing", region_name="us-east-1")
        for _ in range(100):  # the server takes a moment to listen
            try:
                client.create_bucket(Bucket="bucket")
                break
            except Exception:
                time.sleep(0.1)
        yield env, client, tmp / "requests.log"
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()


def sqs(env, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", "sqs.cli", *args], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def keys(client, prefix: str) -> list[str]:
    pages = client.get_paginator("list_objects_v2").paginate(Bucket="bucket", Prefix=prefix)
    return [o["Key"] for page in pages for o in page.get("Contents", [])]


def writes(log: Path) -> list[str]:
    """The object keys in the order the server made them visible: a plain PUT, or the completion (a POST with
    uploadId) of a multipart upload."""
    done = []
    for line in log.read_text().splitlines():
        m = re.search(r'"(PUT|POST) /bucket/([^ ?]+)(\?[^ ]*)? HTTP', line)
        if m and ((m.group(1) == "PUT" and "partNumber" not in (m.group(3) or "")) or
                  (m.group(1) == "POST" and "uploadId=" in (m.group(3) or ""))):
            done.append(m.group(2))
    return done


def assert_manifest_last(log: Path, folder: str) -> None:
    mine = [k for k in writes(log) if k.startswith(folder + "/")]
    assert mine and mine[-1] == f"{folder}/manifest.json", mine[-3:]
    assert mine.count(f"{folder}/manifest.json") == 1


def test_the_smoke_pipeline_on_an_s3_root_publishes_manifests_last_and_reruns_from_the_bucket(s3):
    env, client, log = s3
    done = sqs(env, "run", str(SMOKE), "--root", "s3://bucket/runs", "--only", "ingest", *SMALL)
    assert done.returncode == 0, done.stderr[-4000:]
    assert "2 stage(s) computed, 0 cached; outputs in s3://bucket/runs" in done.stdout
    stored = keys(client, "runs/")
    for stage in ("synth", "ingest"):
        (manifest,) = [k for k in stored if re.fullmatch(rf"runs/{stage}/[0-9a-f]{{16}}/manifest\.json", k)]
        assert_manifest_last(log, manifest.rsplit("/", 1)[0])
    ingest = [k for k in stored if k.startswith("runs/ingest/")]
    assert any(k.endswith("/dataset/samples.parquet") for k in ingest)
    assert any(re.search(r"/dataset/shards/shard_00000_[0-9a-f]{10}\.zarr/zarr\.json$", k) for k in ingest)
    assert any(re.fullmatch(r"runs/_runs/smoke-[0-9-]+-[0-9a-f]{4}/events\.jsonl", k) for k in stored)
    assert any(k.endswith("/logs/ingest.log") for k in stored)

    again = sqs(env, "run", str(SMOKE), "--root", "s3://bucket/runs", "--only", "ingest", *SMALL)
    assert again.returncode == 0, again.stderr[-4000:]
    # `--only ingest` needs nothing upstream of a cache hit: one cached stage, and no Ray started for it.
    assert "0 stage(s) computed, 1 cached" in again.stdout and "ingest=" in again.stderr
    assert re.search(r"events: s3://bucket/runs/_runs/smoke-\S+/events\.jsonl", again.stdout)

    status = sqs(env, "status", str(SMOKE), "--root", "s3://bucket/runs", *SMALL, timeout=120)
    assert status.returncode == 0, status.stderr
    rows = {line.split()[0]: line.split()[1] for line in status.stdout.splitlines()[2:]}
    assert rows["synth"] in ("done", "cached") and rows["ingest"] in ("done", "cached")
    assert re.search(r"ingest\s+\S+\s+[0-9a-f]{16}\s+\S+s\s+s3://bucket/runs/ingest/[0-9a-f]{16}", status.stdout)
    assert rows["pretrain"] == "missing"


def test_sqs_ingest_writes_into_the_store_with_the_manifest_last_or_refuses_clearly(s3, tmp_path):
    env, client, log = s3
    synth = sqs(env, "synth", "--out", str(tmp_path / "nuscenes"), "--scenes", "1", "--samples-per-scene", "2",
                "--image-size", "45x80")
    assert synth.returncode == 0, synth.stderr
    args = ["ingest", "--source", str(tmp_path / "nuscenes"), "--format", "nuscenes", "--image-size", "32x88",
            "--shard-size", "1"]
    done = sqs(env, *args, "--out", "s3://bucket/datasets/smoke")
    assert done.returncode == 0, done.stderr[-4000:]
    stored = keys(client, "datasets/smoke/")
    assert {"datasets/smoke/manifest.json", "datasets/smoke/samples.parquet",
            "datasets/smoke/quarantine.parquet"} <= set(stored)
    assert len({k.split("/")[3] for k in stored if k.startswith("datasets/smoke/shards/shard_")}) == 2
    assert_manifest_last(log, "datasets/smoke")
    assert not (Path.cwd() / "s3:").exists() and not (REPO / "s3:").exists()

    bucket_root = sqs(env, *args, "--out", "s3://bucket")
    assert bucket_root.returncode == 2 and "name a folder inside the bucket" in bucket_root.stderr
    no_bucket = sqs(env, *args, "--out", "s3://no-such-bucket/x")
    assert no_bucket.returncode == 1 and "cannot reach the store" in no_bucket.stderr, no_bucket.stderr
