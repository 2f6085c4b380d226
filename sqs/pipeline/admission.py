"""How many training stages a run starts at once: as many as the cluster's CPUs and GPUs can hold.

A training stage's task takes no CPU (it only waits on Ray Train, sqs/pipeline/resources.py), so Ray alone would
start every training stage whose inputs are ready, all at once: a 48-branch study on a 2-core machine starts 48
Ray Train controllers, whose start-ups and polling take the cores and whose processes fill the memory before a
single training worker can run. The executor (executor.py) therefore submits a training stage only while the
workers of those it has admitted fit the cluster's CPUs and GPUs, read again at every check so that a growing
cluster admits more. One training stage is always admitted, however large: a trainer bigger than the cluster
still starts, and waits for nodes (an autoscaler's) as before.
"""

from collections.abc import Callable
from dataclasses import dataclass, field

from sqs.pipeline.resources import TrainResources

EPS = 1e-9  # fractional CPUs add up with rounding


def demand(train: TrainResources) -> dict[str, float]:
    """The CPUs and GPUs a training stage's workers take."""
    per_worker = train.per_worker()
    return {kind: train.num_workers * per_worker.get(kind, 0) for kind in ("CPU", "GPU")}


@dataclass
class Admission:
    """admit(node, train, capacity) says whether that training stage may start now, given capacity() -> the
    cluster's resources now (`ray.cluster_resources`, read only when something is already admitted), and if so
    counts its workers until release(node)."""

    admitted: dict[str, dict[str, float]] = field(default_factory=dict)

    def admit(self, node_id: str, train: TrainResources, capacity: Callable[[], dict]) -> bool:
        want = demand(train)
        if self.admitted:
            have = capacity()
            for kind, amount in want.items():
                used = sum(d[kind] for d in self.admitted.values())
                if amount > 0 and used + amount > have.get(kind, 0.0) + EPS:
                    return False
        self.admitted[node_id] = want
        return True

    def release(self, node_id: str) -> None:
        self.admitted.pop(node_id, None)
