"""Training stages start only as far as the cluster holds their workers (sqs/pipeline/admission.py)."""

from sqs.pipeline.admission import Admission, demand
from sqs.pipeline.resources import TrainResources

ONE_CPU = TrainResources(num_workers=1, cpus_per_worker=1.0)


def test_two_cores_hold_two_one_core_trainers_and_a_freed_core_admits_the_next():
    cluster = {"CPU": 2.0}
    admission = Admission()
    capacity = lambda: cluster  # noqa: E731
    assert [admission.admit(f"ft{i}", ONE_CPU, capacity) for i in range(4)] == [True, True, False, False]
    admission.release("ft0")
    assert admission.admit("ft2", ONE_CPU, capacity) and not admission.admit("ft3", ONE_CPU, capacity)
    cluster["CPU"] = 4.0  # the cluster grew: read again at every check
    assert admission.admit("ft3", ONE_CPU, capacity)


def test_a_trainer_larger_than_the_cluster_starts_alone_and_gpus_count_apart():
    admission, two_cpus = Admission(), lambda: {"CPU": 2.0}
    big = TrainResources(num_workers=8, use_gpu=True)
    assert demand(big) == {"CPU": 8.0, "GPU": 8}
    assert admission.admit("pretrain", big, two_cpus)  # nothing admitted: it starts (and waits for nodes)
    assert not admission.admit("ft", ONE_CPU, two_cpus)
    admission.release("pretrain")
    half = TrainResources(num_workers=4, cpus_per_worker=0.5)
    assert admission.admit("a", half, two_cpus) and admission.admit("b", ONE_CPU, two_cpus) is False  # 2 of 2 taken
    gpu_box, box = Admission(), lambda: {"CPU": 16.0, "GPU": 1.0}
    one_gpu = TrainResources(num_workers=1, use_gpu=True)
    assert gpu_box.admit("g0", one_gpu, box) and not gpu_box.admit("g1", one_gpu, box)
    assert gpu_box.admit("c", ONE_CPU, box)
