"""What a stage asks of the cluster: its Ray task (`resources`) and, for training stages, its Ray Train run (`train`).

Both come from plain tables in the pipeline file. Neither is part of a stage's cache key: they say where and how
a stage runs, not what it computes, so moving a pipeline from a laptop to a cluster reuses every cached output.
Anything that changes results (the global batch size, say) belongs in the stage's parameters.
"""

from dataclasses import dataclass, field
from typing import Annotated

from sqs.pipeline.config import NON_NEGATIVE, POSITIVE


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

    def task_options(self, trains: bool) -> dict:
        """Keyword arguments for `remote_fn.options(...)`."""
        cpus = self.num_cpus if self.num_cpus is not None else (0 if trains else 1)
        opts = {"num_cpus": cpus, "num_gpus": self.num_gpus, "max_retries": self.max_retries}
        if self.memory is not None:
            opts["memory"] = self.memory
        if self.resources:
            opts["resources"] = dict(self.resources)
        return opts


@dataclass
class TrainResources:
    """A training stage's Ray Train settings (`[stages.NAME.train]`), handed to the stage as `ctx.train`."""

    num_workers: Annotated[int, POSITIVE] = 1
    use_gpu: bool = False
    cpus_per_worker: Annotated[float, NON_NEGATIVE] = 1.0
    gpus_per_worker: Annotated[float, NON_NEGATIVE] | None = None  # None: 1 when use_gpu
    # FailureConfig: restarts of the worker group from the last checkpoint
    max_failures: Annotated[int, NON_NEGATIVE] = 0

    def scaling_config(self):
        """A `ray.train.ScalingConfig` for these workers."""
        from ray.train import ScalingConfig

        per_worker = {"CPU": self.cpus_per_worker}
        if self.use_gpu:
            per_worker["GPU"] = 1 if self.gpus_per_worker is None else self.gpus_per_worker
        return ScalingConfig(num_workers=self.num_workers, use_gpu=self.use_gpu, resources_per_worker=per_worker)

    def failure_config(self):
        """A `ray.train.FailureConfig` allowing `max_failures` restarts."""
        from ray.train import FailureConfig

        return FailureConfig(max_failures=self.max_failures)
