# Ray cluster launcher config for AWS (Ray 2.61).
#   ray up cluster/aws.yaml                                      # head only; workers scale with demand
#   cluster/submit.sh pipelines/<file>.toml --root /mnt/shared/runs
#   ray down cluster/aws.yaml
# Offline check: tests/test_cluster.py validates this file against the schema inside Ray.
cluster_name: sqs
max_workers: 10  # all worker types together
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
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge  # 32 vCPU, 64 GiB
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  gpu:  # pre-training and fine-tuning: one Ray Train worker per GPU
    min_workers: 0
    max_workers: 2
    resources: {}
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
initialization_commands:
  - sudo mkdir -p /mnt/shared
  - mountpoint -q /mnt/shared || sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport fs-REPLACE-ME.efs.us-west-2.amazonaws.com:/ /mnt/shared
  - sudo chmod 1777 /mnt/shared

# The project's dependencies; the code itself arrives with each job (`ray job submit --working-dir .`).
setup_commands:
  - pip install -q "zarr>=3.0" "opencv-python-headless>=4.9" "mcap>=1.2" "torch>=2.4" "pyarrow>=15"
  - mkdir -p /mnt/shared/runs /mnt/shared/scratch

# SQS_SCRATCH reaches every stage task through the environment `ray start` passes to its workers.
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; SQS_SCRATCH=/mnt/shared/scratch ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; SQS_SCRATCH=/mnt/shared/scratch ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
