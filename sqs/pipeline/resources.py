"""What a stage asks of the cluster: its Ray task (`resources`) and, for training stages, its Ray Train run (`train`).

Both come from plain tables in the pipeline file. Neither is part of a stage's cache key: they say where and how
a stage runs, not what it computes, so moving a pipeline from a laptop to a cluster reuses every cached output.
Anything that changes results (the global batch size, say) belongs in the stage's parameters.

**Keeping 0-CPU stage tasks off the head.** A stage task that asks no CPU (ingest, export, the Ray Train
launchers) fits on any node, the head included, which also runs the driver and has the least memory; parsing
the trainval tables takes several GB. The cluster files (cluster/) give every worker node a custom resource,
`sqs_worker` (WORKER_RESOURCE, 1000 units), that the head lacks, and the executor adds `sqs_worker: 0.001` to
every 0-CPU stage task when the cluster uses it: when a live node advertises it, or when `$SQS_WORKER_RESOURCE`
names it (the cluster files set it on the head, so the driver asks for it before the autoscaler has started any
worker). A local Ray or a test cluster without it is left alone: there, a 0-CPU task runs wherever it fits.
`SQS_WORKER_RESOURCE=` (empty) turns it off.
"""

import os
from dataclasses import dataclass, field
from typing import Annotated

from sqs.config import NON_NEGATIVE, POSITIVE


@dataclass
class TaskResources:
    """Options of the Ray task that runs the stage (`[stages.NAME.resources]`).

    A stage that launches Ray Train (it has a `train` table) defaults to 0 CPUs: the task only waits on `fit()`,
    and a CPU held by the waiting launcher is a CPU a training worker cannot have. `max_retries` defaults to 0 so
    that a failed stage fails the run instead of silently starting over; training retries are Train's job
    (`train.max_failures`).
    """

    num_cpus: Annotated[float, NON_NEGATIVE] | None = None  # None: 1, or 0 for a stage with a train table
    num_gpus: Annotated[float, NON_NEGATIVE] = 0
    memory: Annotated[int, POSITIVE] | None = None  # bytes
    resources: dict = field(default_factory=dict)  # custom Ray resources, e.g. {"big_disk": 1}
    max_retries: Annotated[int, NON_NEGATIVE] = 0

    def cpus(self, trains: bool) -> float:
        return self.num_cpus if self.num_cpus is not None else (0 if trains else 1)

    def task_options(self, trains: bool, worker_resource: str = "") -> dict:
        """Keyword arguments for `remote_fn.options(...)`; a 0-CPU task also asks `worker_resource` (the name
        from `worker_resource_in_use()`, "" for none) so that it runs on a worker node, not on the head."""
        cpus = self.cpus(trains)
        opts = {"num_cpus": cpus, "num_gpus": self.num_gpus, "max_retries": self.max_retries}
        if self.memory is not None:
            opts["memory"] = self.memory
        custom = dict(self.resources)
        if worker_resource and cpus == 0 and worker_resource not in custom:
            custom[worker_resource] = WORKER_SHARE
        if custom:
            opts["resources"] = custom
        return opts


WORKER_RESOURCE = "sqs_worker"  # the custom resource only worker nodes advertise (cluster/*.yaml)
WORKER_SHARE = 0.001  # what one 0-CPU stage task takes of it: 1000 units hold any number of stage tasks


def worker_resource_in_use(cluster_resources: dict) -> str:
    """The name of the worker-only resource to ask for, or "": `$SQS_WORKER_RESOURCE` when it is set (empty
    turns it off), else WORKER_RESOURCE when the cluster (`ray.cluster_resources()`) advertises it."""
    named = os.environ.get("SQS_WORKER_RESOURCE")
    if named is not None:
        return named.strip()
    return WORKER_RESOURCE if cluster_resources.get(WORKER_RESOURCE, 0) > 0 else ""


@dataclass
class TrainResources:
    """A training stage's Ray Train settings (`[stages.NAME.train]`), handed to the stage as `ctx.train`."""

    num_workers: Annotated[int, POSITIVE] = 1
    use_gpu: bool = False
    cpus_per_worker: Annotated[float, NON_NEGATIVE] = 1.0
    gpus_per_worker: Annotated[float, NON_NEGATIVE] | None = None  # None: 1 when use_gpu
    # FailureConfig: restarts of the worker group from the last checkpoint
    max_failures: Annotated[int, NON_NEGATIVE] = 0

    def per_worker(self) -> dict[str, float]:
        """What one worker takes: its CPUs, and its GPUs when use_gpu."""
        per_worker = {"CPU": self.cpus_per_worker}
        if self.use_gpu:
            per_worker["GPU"] = 1 if self.gpus_per_worker is None else self.gpus_per_worker
        return per_worker

    def scaling_config(self):
        """A `ray.train.ScalingConfig` for these workers."""
        from ray.train import ScalingConfig

        return ScalingConfig(num_workers=self.num_workers, use_gpu=self.use_gpu, resources_per_worker=self.per_worker())

    def failure_config(self):
        """A `ray.train.FailureConfig` allowing `max_failures` restarts."""
        from ray.train import FailureConfig

        return FailureConfig(max_failures=self.max_failures)


def current_node() -> str:
    """The Ray node id (hex) of the calling process, "" outside Ray: where a stage task or one of its own tasks
    ran, as the event log records it."""
    import ray

    return ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
