# Ray cluster launcher config for on-premise machines (the `local` provider, Ray 2.61): the launcher SSHes into
# the listed hosts and starts Ray in the same Docker image on each.
#   ray up cluster/local.yaml
#   cluster/submit.sh pipelines/<file>.toml --root /mnt/shared/runs
#   ray down cluster/local.yaml
# Every host needs Docker (with the NVIDIA container toolkit on GPU hosts), SSH access with the key below, and
# a shared filesystem (NFS, Lustre, ...) mounted at /mnt/shared: the run root.
cluster_name: sqs-onprem
auth_mode: token  # `ray up` ships your ~/.ray/auth_token to the head

provider:
  type: local
  head_ip: 10.0.0.10  # replace with your machines
  worker_ips: [10.0.0.11, 10.0.0.12, 10.0.0.13]

auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519

# With the local provider every listed worker joins; the autoscaler may release idle ones after this long.
idle_timeout_minutes: 30

docker:
  image: rayproject/ray:2.61.0-py311-gpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --shm-size=16g
    - -v /mnt/shared:/mnt/shared

# The checkout `ray up` runs from, copied to every node and installed with the pinned versions.
file_mounts:
  /home/ray/sqs: .
rsync_exclude: [".git", ".venv*", "runs", "out", "**/*.zarr", "**/__pycache__"]

# The shared filesystem must be writable by group 100 (`users`, the group of the image's `ray` user), not by
# everyone: `chgrp 100 /mnt/shared && chmod 2775 /mnt/shared` once, on the file server.
setup_commands:
  - pip install -q -c /home/ray/sqs/cluster/constraints.txt "/home/ray/sqs[cuda]"
  # gsplat's CUDA extension, built once on each GPU node before Ray starts (not by the first training step);
  # a build error fails the node's setup here, where it is seen
  - >-
    if nvidia-smi -L > /dev/null 2>&1; then TORCH_CUDA_ARCH_LIST="7.5;8.0;8.6;8.9;9.0" python -c "from
    gsplat.cuda._backend import _C; assert _C is not None, 'gsplat found no CUDA toolkit on this GPU node'"; fi
  - umask 0002 && mkdir -p /mnt/shared/runs /mnt/shared/scratch

# The head only schedules (0 CPUs), as on AWS; drop --num-cpus=0 to let it run stages too. Workers advertise
# `sqs_worker`, which 0-CPU stage tasks ask for (sqs/pipeline/resources.py), so those stay off the head.
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; umask 0002; SQS_SCRATCH=/mnt/shared/scratch SQS_WORKER_RESOURCE=sqs_worker ray start --head --port=6379 --num-cpus=0 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; umask 0002; SQS_SCRATCH=/mnt/shared/scratch SQS_WORKER_RESOURCE=sqs_worker
    ray start --address=$RAY_HEAD_IP:6379 --resources='{"sqs_worker": 1000}'
