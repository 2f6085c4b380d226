# Ray cluster launcher config for AWS (Ray 2.61).
#   ray up cluster/aws.yaml                                      # head only; workers scale with demand
#   cluster/submit.sh pipelines/<file>.toml --root /mnt/shared/runs
#   ray down cluster/aws.yaml
# Offline check: tests/test_cluster.py validates this file against the schema inside Ray.
cluster_name: sqs
max_workers: 12  # all worker types together
upscaling_speed: 1.0
idle_timeout_minutes: 10
# Token auth (Ray 2.61's default): `ray up` ships your local ~/.ray/auth_token (creating one if needed) to the
# head, so `ray job submit` from this machine is already authenticated.
auth_mode: token

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false  # terminate idle workers instead of stopping them

auth:
  ssh_user: ubuntu

# Every node runs the same Ray image as the client (ray 2.61.0, Python 3.11, CUDA).
docker:
  image: rayproject/ray:2.61.0-py311-gpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --shm-size=16g  # torch DataLoader workers and the Ray object store share /dev/shm
    - -v /mnt/shared:/mnt/shared  # the shared run root, mounted on the host below

# The checkout `ray up` runs from, copied to every node and installed there with the pinned versions (below).
file_mounts:
  /home/ray/sqs: .
rsync_exclude: [".git", ".venv*", "runs", "out", "**/*.zarr", "**/__pycache__"]

# Resources are stated, not detected, so that `sqs capacity --cluster-file cluster/aws.yaml` (and
# `cluster/submit.sh --cluster-file ...`) can check a pipeline against the most this cluster can start.
# `sqs_worker` is on workers only: stage tasks that ask no CPU (ingest, export, the Ray Train launchers) ask for
# a share of it, which keeps them off the head (sqs/pipeline/resources.py).
available_node_types:
  head:
    resources: {"CPU": 0}  # the head schedules and runs the `sqs run` driver; stages run on workers
    node_config:
      InstanceType: m5.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  cpu:  # ingest: one shard task per core
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 32, "sqs_worker": 1000}
    node_config:
      InstanceType: c6i.8xlarge  # 32 vCPU, 64 GiB
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  # Pre-training and fine-tuning: one Ray Train worker per GPU. The nuScenes pipelines train on 8 GPUs
  # (num_workers = 8, 4 CPUs each): 2 nodes hold one run, 4 let the scratch and sqs branches train side by side.
  gpu:
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 48, "GPU": 4, "sqs_worker": 1000}
    node_config:
      InstanceType: g5.12xlarge  # 4x A10G 24 GiB, 48 vCPU
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 500}

head_node_type: head

# Shared run root: an EFS file system (NFS) mounted at /mnt/shared on every host. Replace the DNS name with
# your file system's; it must allow NFS (port 2049) from the cluster's security group. A shared POSIX root lets
# stages publish by rename and lets ingest's shard tasks on several nodes write into one output folder. To use
# S3 instead, run with `--root s3://BUCKET/runs` and keep SQS_SCRATCH on this mount (see cluster/README.md).
# The root belongs to group 100 (`users`, the group of the image's `ray` user) and is writable by that group,
# not by everyone; setgid keeps new folders in the group, and Ray runs with umask 0002 so that the files one
# node writes stay writable for the others.
initialization_commands:
  - sudo mkdir -p /mnt/shared
  - mountpoint -q /mnt/shared || sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport fs-REPLACE-ME.efs.us-west-2.amazonaws.com:/ /mnt/shared
  - sudo chgrp 100 /mnt/shared && sudo chmod 2775 /mnt/shared

# The project, installed from the checkout above with every dependency at the version the tests passed with
# (cluster/constraints.txt), so that all nodes run the same versions; each job's working dir
# (`ray job submit --working-dir .`) then brings the code of the commit you submit from.
setup_commands:
  - pip install -q -c /home/ray/sqs/cluster/constraints.txt "/home/ray/sqs[cuda]"
  # gsplat's CUDA extension, built once on each GPU node before Ray starts (not by the first training step);
  # a build error fails the node's setup here, where it is seen
  - >-
    if nvidia-smi -L > /dev/null 2>&1; then TORCH_CUDA_ARCH_LIST="7.5;8.0;8.6;8.9;9.0" python -c "from
    gsplat.cuda._backend import _C; assert _C is not None, 'gsplat found no CUDA toolkit on this GPU node'"; fi
  - umask 0002 && mkdir -p /mnt/shared/runs /mnt/shared/scratch

# SQS_SCRATCH and SQS_WORKER_RESOURCE reach the driver and every stage task through the environment `ray start`
# passes on; the head names the worker-only resource so that the driver asks for it before the autoscaler has
# started any worker.
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; umask 0002; SQS_SCRATCH=/mnt/shared/scratch SQS_WORKER_RESOURCE=sqs_worker ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; umask 0002; SQS_SCRATCH=/mnt/shared/scratch SQS_WORKER_RESOURCE=sqs_worker ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
