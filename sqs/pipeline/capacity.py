"""What a pipeline asks of a cluster, and whether a cluster can give it: the check `cluster/submit.sh` runs
before submitting (`sqs capacity`).

A pipeline asks, per stage that may run: its own task (`[stages.NAME.resources]`), for a training stage its Ray
Train workers, all at once (`[stages.NAME.train]`: `num_workers` bundles of `cpus_per_worker` CPUs and
`gpus_per_worker` GPUs), and for export with `num_gpus` its shard tasks (one GPU task must fit somewhere). A
cluster is a list of nodes, each a dict of resources: the live nodes (`live_nodes`, through the dashboard
address `ray job submit` uses), or the most an autoscaling cluster can start, read from its file
(`file_nodes`: cluster/aws.yaml, cluster/raycluster.yaml; the head counts once, every worker type
`max_workers` / `maxReplicas` times). An ask fits when its bundles can be placed on the nodes, each bundle
inside one node, as Ray places them; what does not fit is said with the numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from sqs.pipeline.resources import worker_resource_in_use


@dataclass
class Ask:
    node: str  # the node id, e.g. "pretrain", "finetune_occupancy[sqs]"
    what: str  # "stage task", "Ray Train workers", "shard tasks"
    bundle: dict  # the resources of one unit, e.g. {"CPU": 4, "GPU": 1}
    count: int  # units that must be placed at the same time

    def __str__(self) -> str:
        unit = ", ".join(f"{k} {v:g}" for k, v in self.bundle.items())
        return f"{self.node}: {self.count} x {{{unit}}} ({self.what})"


def check(graph, nodes: list[dict], only=()) -> list[str]:
    """What `graph` (run with `--only ONLY`) asks that `nodes` cannot hold; [] when it fits. 0-CPU stage tasks
    ask for the worker-only resource when the nodes advertise it, as the executor has them do."""
    totals = {}
    for node in nodes:
        for k, v in node.items():
            totals[k] = totals.get(k, 0) + v
    return missing(pipeline_asks(graph, only, worker_resource_in_use(totals)), nodes)


def pipeline_asks(graph, only=(), worker_resource: str = "") -> list[Ask]:
    """The asks of every node `sqs run --only ONLY` may run (all of them, and their inputs, when `only` is
    empty). `worker_resource`: the worker-only resource 0-CPU stage tasks ask for (resources.py)."""
    ids = graph.select(only) if only else list(graph.nodes)
    ids = set(ids) | graph.ancestors(ids)
    asks = []
    for node in (n for n in graph.nodes.values() if n.id in ids):
        opts = node.resources.task_options(node.train is not None, worker_resource)
        asks.append(Ask(node.id, "stage task", _nonzero({"CPU": opts["num_cpus"], "GPU": opts["num_gpus"],
                                                         **opts.get("resources", {})}), 1))
        if node.train is not None:
            t = node.train
            gpus = (1 if t.gpus_per_worker is None else t.gpus_per_worker) if t.use_gpu else 0
            asks.append(Ask(node.id, "Ray Train workers", _nonzero({"CPU": t.cpus_per_worker, "GPU": gpus}),
                            t.num_workers))
        if node.kind == "export" and node.params.get("num_gpus", 0):
            asks.append(Ask(node.id, "shard tasks", {"CPU": 1, "GPU": node.params["num_gpus"]}, 1))
    return asks


def placeable(bundle: dict, nodes: list[dict]) -> int:
    """How many copies of `bundle` fit on `nodes` at once, each copy inside one node."""
    total = 0
    for node in nodes:
        fits = [math.floor(node.get(k, 0) / v + 1e-9) for k, v in bundle.items() if v > 0]
        total += min(fits) if fits else 1_000_000
    return total


def missing(asks: list[Ask], nodes: list[dict]) -> list[str]:
    """One line per ask the nodes cannot hold, with what they offer instead; [] when everything fits."""
    lines = []
    for ask in asks:
        if not ask.bundle:  # asks nothing (a 0-CPU task on a cluster without the worker resource): fits anywhere
            continue
        room = placeable(ask.bundle, nodes)
        if room >= ask.count:
            continue
        offered = ", ".join(f"{k} {sum(n.get(k, 0) for n in nodes):g}" for k in ask.bundle)
        biggest = ", ".join(f"{k} {max((n.get(k, 0) for n in nodes), default=0):g}" for k in ask.bundle)
        lines.append(f"{ask}: room for {room}; the cluster has {offered} in all, at most {biggest} on one node")
    return lines


def live_nodes(address: str) -> list[dict]:
    """The total resources of every alive node of the cluster whose dashboard is at `address`
    (http://host:8265), through Ray's state API (it sends the auth token as `ray job submit` does)."""
    from ray.util.state import list_nodes

    return [dict(n.resources_total) for n in list_nodes(address=address, detail=True, raise_on_missing_output=False)
            if n.state == "ALIVE"]


def file_nodes(path: str | Path) -> list[dict]:
    """The most nodes an autoscaling cluster file can start, as resource dicts: a `ray up` launcher YAML
    (aws.yaml: `available_node_types` with explicit `resources` and `max_workers`) or a KubeRay RayCluster or
    RayJob (the containers' cpu and nvidia.com/gpu limits, rayStartParams `num-cpus` / `resources`, and
    `maxReplicas`)."""
    import yaml

    docs = [d for d in yaml.safe_load_all(Path(path).read_text()) if d]
    if len(docs) == 1 and "available_node_types" in docs[0]:
        return _launcher_nodes(docs[0], path)
    if len(docs) == 1 and docs[0].get("kind") in ("RayCluster", "RayJob"):
        spec = docs[0]["spec"]
        return _kuberay_nodes(spec["rayClusterSpec"] if docs[0]["kind"] == "RayJob" else spec)
    raise ValueError(f"{path}: neither a ray up launcher file with available_node_types nor a KubeRay "
                     "RayCluster / RayJob")


def _launcher_nodes(raw: dict, path) -> list[dict]:
    nodes = []
    for name, node_type in raw["available_node_types"].items():
        resources = node_type.get("resources") or {}
        if "CPU" not in resources:
            raise ValueError(f"{path}: available_node_types.{name}.resources states no CPU count; state CPU "
                             "(and GPU) so that the capacity can be read offline")
        count = 1 if name == raw.get("head_node_type") else node_type.get("max_workers", 0)
        nodes += [dict(resources) for _ in range(count)]
    return nodes


def _kuberay_nodes(spec: dict) -> list[dict]:
    nodes = [_pod_resources(spec["headGroupSpec"])]
    for group in spec.get("workerGroupSpecs", []):
        nodes += [_pod_resources(group) for _ in range(group.get("maxReplicas", group.get("replicas", 0)))]
    return nodes


def _pod_resources(group: dict) -> dict:
    import json

    params = group.get("rayStartParams", {})
    limits = group["template"]["spec"]["containers"][0].get("resources", {}).get("limits", {})
    resources = {"CPU": float(params.get("num-cpus", _quantity(limits.get("cpu", "0")))),
                 "GPU": float(params.get("num-gpus", limits.get("nvidia.com/gpu", 0)))}
    if "resources" in params:  # a JSON object, quoted once more for KubeRay: '"{\"sqs_worker\": 1000}"'
        text = params["resources"].strip()
        resources.update(json.loads(json.loads(text) if text.startswith('"') else text))
    return resources


def _quantity(cpu: str) -> float:
    """A Kubernetes CPU quantity ("16", "500m") in cores."""
    cpu = str(cpu)
    return float(cpu[:-1]) / 1000 if cpu.endswith("m") else float(cpu)


def _nonzero(bundle: dict) -> dict:
    return {k: v for k, v in bundle.items() if v}

