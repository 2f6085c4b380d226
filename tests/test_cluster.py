"""cluster/: launcher YAMLs against the schema inside Ray, KubeRay manifests against the operator's required
fields, what the deployable files promise (pinned installs, capacity for the nuScenes pipelines, pods that run
as non-root, a root no one but the group writes, images by digest), and the submit wrapper's command line
(dry run; tests/test_cluster_submit.py submits for real)."""

import copy
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import ray
import yaml
from ray.autoscaler._private.util import prepare_config, validate_config

from sqs.pipeline.capacity import check, file_nodes
from sqs.pipeline.constraints import closure
from sqs.pipeline.graph import load
from sqs.pipeline.resources import WORKER_RESOURCE

CLUSTER = Path(__file__).resolve().parents[1] / "cluster"
REPO = CLUSTER.parent
IMAGE_TAG = re.compile(r"^rayproject/ray:(\d+\.\d+\.\d+)-py311(-gpu)?$")

# Spec keys of the ray.io/v1 CRDs (KubeRay 1.5): anything else is a typo the operator would prune or reject.
RAYJOB_SPEC = {"activeDeadlineSeconds", "backoffLimit", "clusterSelector", "deletionStrategy", "entrypoint",
               "entrypointNumCpus", "entrypointNumGpus", "entrypointResources", "jobId", "managedBy", "metadata",
               "preRunningDeadlineSeconds", "rayClusterSpec", "runtimeEnvYAML", "shutdownAfterJobFinishes",
               "submissionMode", "submitterConfig", "submitterPodTemplate", "suspend", "ttlSecondsAfterFinished"}
RAYCLUSTER_SPEC = {"authOptions", "autoscalerOptions", "enableInTreeAutoscaling", "gcsFaultToleranceOptions",
                   "headGroupSpec", "headServiceAnnotations", "managedBy", "rayVersion", "suspend",
                   "workerGroupSpecs"}
WORKER_GROUP = {"groupName", "replicas", "minReplicas", "maxReplicas", "rayStartParams", "template", "numOfHosts",
                "idleTimeoutSeconds", "scaleStrategy", "suspend"}


def launcher(name):
    return yaml.safe_load((CLUSTER / name).read_text())


@pytest.mark.parametrize("name", ["aws.yaml", "local.yaml"])
def test_launcher_yaml_validates_against_rays_schema(name):
    raw = launcher(name)
    validate_config(prepare_config(copy.deepcopy(raw)))  # raises on any schema or semantic error
    assert raw["auth_mode"] == "token"
    assert IMAGE_TAG.match(raw["docker"]["image"]).group(1) == ray.__version__


def test_the_schema_check_catches_a_typo():
    raw = launcher("aws.yaml")
    raw["available_node_types"]["gpu"]["max_worker"] = 2
    with pytest.raises(Exception, match="max_worker"):
        validate_config(prepare_config(raw))


def test_aws_cluster_has_a_cpu_free_head_and_bounded_cpu_and_gpu_workers():
    raw = launcher("aws.yaml")
    types = raw["available_node_types"]
    assert types[raw["head_node_type"]]["resources"] == {"CPU": 0}
    assert types["cpu"]["node_config"]["InstanceType"].startswith("c")
    assert types["gpu"]["node_config"]["InstanceType"].startswith(("g", "p"))
    workers = [t for n, t in types.items() if n != raw["head_node_type"]]
    assert all(0 <= t["min_workers"] <= t["max_workers"] for t in workers)
    assert sum(t["max_workers"] for t in workers) <= raw["max_workers"]
    assert "--num-cpus=0" in " ".join(launcher("local.yaml")["head_start_ray_commands"])


def kube(name):
    return [d for d in yaml.safe_load_all((CLUSTER / name).read_text()) if d]


def cluster_spec(doc):
    return doc["spec"]["rayClusterSpec"] if doc["kind"] == "RayJob" else doc["spec"]


@pytest.mark.parametrize("name,kind", [("raycluster.yaml", "RayCluster"), ("rayjob.yaml", "RayJob")])
def test_kuberay_manifests_carry_the_fields_the_operator_requires(name, kind):
    (doc,) = kube(name)
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == kind and doc["metadata"]["name"]
    spec = cluster_spec(doc)
    assert set(spec) <= RAYCLUSTER_SPEC
    assert spec["rayVersion"] == ray.__version__
    assert spec["authOptions"]["mode"] == "token"
    assert spec["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    head = spec["headGroupSpec"]["template"]["spec"]["containers"]
    assert head and head[0]["image"] and {p["containerPort"] for p in head[0]["ports"]} == {6379, 8265}
    groups = spec["workerGroupSpecs"]
    assert all(set(g) <= WORKER_GROUP and g["groupName"] for g in groups)
    assert all(g["minReplicas"] <= g["replicas"] <= g["maxReplicas"] for g in groups)
    assert len({g["groupName"] for g in groups}) == len(groups)
    gpu = [g for g in groups if "nvidia.com/gpu" in g["template"]["spec"]["containers"][0]["resources"]["limits"]]
    assert gpu, "no GPU worker group"
    claims = {v["persistentVolumeClaim"]["claimName"] for pod in [spec["headGroupSpec"], *groups]
              for v in pod["template"]["spec"]["volumes"] if "persistentVolumeClaim" in v}
    assert claims == {kube("pvc.yaml")[0]["metadata"]["name"]}
    assert kube("pvc.yaml")[0]["spec"]["accessModes"] == ["ReadWriteMany"]


def test_rayjob_runs_sqs_run_on_a_pipeline_file_of_this_repository_with_a_shared_root():
    (job,) = kube("rayjob.yaml")
    assert set(job["spec"]) <= RAYJOB_SPEC
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:2] == ["sqs", "run"]
    assert (REPO / Path(argv[2]).relative_to("/home/ray/sqs")).is_file()
    assert argv[argv.index("--root") + 1].startswith("/mnt/shared/")
    (cluster,) = kube("raycluster.yaml")
    assert job["spec"]["rayClusterSpec"] == cluster["spec"]  # one cluster shape, written twice


def test_dockerfile_builds_on_the_ray_image_of_the_manifests():
    base = re.search(r"^FROM (\S+)", (CLUSTER / "Dockerfile").read_text(), re.M).group(1)
    assert IMAGE_TAG.match(base).group(1) == ray.__version__
    assert "WORKDIR /home/ray/sqs" in (CLUSTER / "Dockerfile").read_text()


def submit(*args, env=None):
    full_env = {k: v for k, v in os.environ.items() if not k.startswith(("RAY_ADDRESS", "RAY_API_SERVER"))}
    full_env.update(env or {})
    return subprocess.run(["bash", str(CLUSTER / "submit.sh"), *args], capture_output=True, text=True,
                          env=full_env, cwd="/")


def test_submit_wraps_ray_job_submit_with_working_dir_and_address():
    done = submit("--dry-run", "--address", "http://head:8265", str(REPO / "pipelines" / "smoke.toml"),
                  "--root", "s3://bucket/runs", "--set", "ingest.shard_size=16")
    assert done.returncode == 0, done.stderr
    argv = shlex.split(done.stdout.strip().splitlines()[-1])
    assert argv[:3] == ["ray", "job", "submit"]
    assert argv[argv.index("--address") + 1] == "http://head:8265"
    assert argv[argv.index("--working-dir") + 1] == "."
    assert argv[argv.index("--entrypoint-num-cpus") + 1] == "0"
    assert argv[argv.index("--") + 1:] == ["python", "-m", "sqs.cli", "run", "pipelines/smoke.toml",
                                          "--root", "s3://bucket/runs", "--set", "ingest.shard_size=16"]


def test_submit_takes_the_address_from_the_environment_and_checks_its_arguments():
    done = submit("--dry-run", str(REPO / "pipelines" / "smoke.toml"), "--root", "/mnt/shared/runs",
                  env={"RAY_ADDRESS": "10.0.0.10:8265"})
    assert "--address http://10.0.0.10:8265 " in done.stdout
    done = submit("--dry-run", str(REPO / "pipelines" / "smoke.toml"), env={"RAY_API_SERVER_ADDRESS": "http://a:1",
                                                                             "RAY_ADDRESS": "b:2"})
    assert "--address http://a:1 " in done.stdout and "no --root" in done.stderr
    assert submit("--dry-run").returncode == 2
    assert submit("--dry-run", "/no/such.toml").returncode == 2
    assert submit("--dry-run", "/etc/hostname").returncode == 2  # outside the working dir the job ships
    assert submit("--frobnicate", "x.toml").returncode == 2
    assert submit("--help").returncode == 0


def pods(spec):
    return [spec["headGroupSpec"], *spec["workerGroupSpecs"]]


@pytest.mark.parametrize("name", ["raycluster.yaml", "rayjob.yaml"])
def test_kuberay_pods_run_as_non_root_without_privilege_escalation_on_an_image_pinned_by_digest(name):
    (doc,) = kube(name)
    for pod in pods(cluster_spec(doc)):
        spec = pod["template"]["spec"]
        assert spec["securityContext"]["runAsNonRoot"] is True and spec["securityContext"]["runAsUser"] != 0
        assert spec["securityContext"]["fsGroup"] == spec["securityContext"]["runAsGroup"]  # the shared volume
        for container in spec["containers"]:
            assert container["securityContext"]["allowPrivilegeEscalation"] is False
            assert container["securityContext"]["capabilities"]["drop"] == ["ALL"]
            assert re.fullmatch(r"\S+@sha256:[0-9a-f]{64}", container["image"]), container["image"]


@pytest.mark.parametrize("name", ["aws.yaml", "raycluster.yaml", "rayjob.yaml"])
@pytest.mark.parametrize("pipeline", ["nuscenes-occupancy.toml", "nuscenes-detection.toml", "smoke.toml"])
def test_the_cluster_files_can_hold_what_the_pipelines_ask(name, pipeline):
    nodes = file_nodes(CLUSTER / name)
    assert check(load(REPO / "pipelines" / pipeline), nodes) == []
    # ... with the GPUs for one 8-GPU training run, and only on workers: the worker-only resource too.
    assert sum(n.get("GPU", 0) for n in nodes) >= 8
    assert WORKER_RESOURCE not in nodes[0] and all(WORKER_RESOURCE in n for n in nodes[1:])


def test_the_capacity_check_names_what_a_smaller_cluster_lacks(tmp_path):
    raw = launcher("aws.yaml")
    raw["available_node_types"]["gpu"]["max_workers"] = 1  # 4 GPUs
    (tmp_path / "small.yaml").write_text(yaml.safe_dump(raw))
    lines = check(load(REPO / "pipelines" / "nuscenes-occupancy.toml"), file_nodes(tmp_path / "small.yaml"))
    assert [line.split(":")[0] for line in lines] == ["pretrain", "finetune_occupancy[scratch]",
                                                      "finetune_occupancy[gs144000]", "finetune_occupancy[sqs]"]
    assert all("8 x {CPU 4, GPU 1} (Ray Train workers): room for 4; the cluster has CPU 304, GPU 4 in all, "
               "at most CPU 48, GPU 4 on one node" in line for line in lines), lines


def test_nodes_install_the_project_with_the_pinned_constraints_and_keep_the_root_group_writable():
    pins = dict(line.split("==") for line in (CLUSTER / "constraints.txt").read_text().splitlines()
                if line and not line.startswith("#"))
    import tomllib

    needed = closure(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"])
    assert set(needed) <= set(pins), set(needed) - set(pins)  # every package the project needs is pinned
    assert {"mcap-protobuf-support", "foxglove-schemas-protobuf", "ray", "torch"} <= set(pins)
    assert pins["ray"] == ray.__version__
    for name in ("aws.yaml", "local.yaml"):
        raw = launcher(name)
        setup = " ".join(raw["setup_commands"])
        assert 'pip install -q -c /home/ray/sqs/cluster/constraints.txt "/home/ray/sqs[cuda]"' in setup
        assert "gsplat.cuda._backend" in setup and "TORCH_CUDA_ARCH_LIST=" in setup  # built before Ray starts
        assert raw["file_mounts"]["/home/ray/sqs"] == "."
        everything = yaml.safe_dump(raw)
        assert "1777" not in everything and "a+w" not in everything
    assert "chmod 2775 /mnt/shared" in " ".join(launcher("aws.yaml")["initialization_commands"])
    docker = (CLUSTER / "Dockerfile").read_text()
    assert "COPY --chown=ray:users cluster/constraints.txt" in docker
    assert 'pip install --no-cache-dir -c cluster/constraints.txt -e ".[cuda]"' in docker and "\nUSER ray" in docker
    # the arch list for the whole image (not one RUN step), and gsplat built as `ray`, after USER, into the
    # extensions folder the nodes read
    assert re.search(r"^ENV TORCH_CUDA_ARCH_LIST=", docker, re.M) and "TORCH_EXTENSIONS_DIR=/home/ray/" in docker
    assert docker.index("\nUSER ray") < docker.index("gsplat.cuda._backend")


def test_the_cuda_extra_pins_gsplat_exactly_and_brings_torchvision():
    import tomllib

    from packaging.requirements import Requirement

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    reqs = {Requirement(r).name: Requirement(r) for r in extras["cuda"]}
    assert set(reqs) == {"torchvision", "gsplat"}
    (gsplat_pin,) = reqs["gsplat"].specifier
    assert gsplat_pin.operator == "==" and gsplat_pin.version.startswith("1.5")  # the extension the image builds
    assert "torchvision" not in " ".join(extras["test"])  # CI's CPU install never pulls it


def test_workers_and_only_workers_advertise_the_worker_resource_in_the_local_launcher():
    raw = launcher("local.yaml")
    assert "--resources" not in " ".join(raw["head_start_ray_commands"])
    assert f'--resources=\'{{"{WORKER_RESOURCE}": 1000}}\'' in " ".join(raw["worker_start_ray_commands"])
    assert all(f"SQS_WORKER_RESOURCE={WORKER_RESOURCE}" in c for c in raw["head_start_ray_commands"][1:])


def test_zero_cpu_stage_tasks_ask_the_worker_resource_only_where_the_cluster_uses_it(monkeypatch):
    from sqs.pipeline.resources import TaskResources, worker_resource_in_use

    monkeypatch.delenv("SQS_WORKER_RESOURCE", raising=False)
    assert worker_resource_in_use({"CPU": 2.0}) == ""  # a laptop, the test suite's one-node Ray
    assert worker_resource_in_use({"CPU": 2.0, WORKER_RESOURCE: 2000.0}) == WORKER_RESOURCE
    monkeypatch.setenv("SQS_WORKER_RESOURCE", WORKER_RESOURCE)  # the head of an autoscaler with no worker yet
    assert worker_resource_in_use({"CPU": 0.0}) == WORKER_RESOURCE
    monkeypatch.setenv("SQS_WORKER_RESOURCE", "")  # turned off
    assert worker_resource_in_use({WORKER_RESOURCE: 1000.0}) == ""
    ingest = TaskResources(num_cpus=0, resources={"big_disk": 1})
    assert ingest.task_options(False, WORKER_RESOURCE)["resources"] == {"big_disk": 1, WORKER_RESOURCE: 0.001}
    assert TaskResources().task_options(True, WORKER_RESOURCE)["resources"] == {WORKER_RESOURCE: 0.001}
    assert "resources" not in TaskResources().task_options(False, WORKER_RESOURCE)  # 1 CPU: never on a 0-CPU head
    assert "resources" not in TaskResources(num_cpus=0).task_options(False, "")


def test_a_bundle_asking_nothing_fits_and_a_gang_must_fit_node_by_node():
    from sqs.pipeline.capacity import Ask, missing, placeable

    nodes = [{"CPU": 8, "GPU": 1}, {"CPU": 8, "GPU": 1}, {"CPU": 3, "GPU": 2}]
    assert placeable({"CPU": 4, "GPU": 1}, nodes) == 2  # the third node has GPUs but too few CPUs for one
    assert missing([Ask("x", "stage task", {}, 1)], nodes) == []
    (line,) = missing([Ask("t", "Ray Train workers", {"CPU": 4, "GPU": 1}, 3)], nodes)
    assert line == ("t: 3 x {CPU 4, GPU 1} (Ray Train workers): room for 2; the cluster has CPU 19, GPU 4 in all, "
                    "at most CPU 8, GPU 2 on one node")
