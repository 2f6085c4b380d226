"""Shared test fixtures: one local Ray instance per session, single-threaded torch, a small synthetic dataset."""

import os

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
# Ray Train polls its workers every 2 s by default; tiny test runs would spend most of their time waiting.
os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.2")
os.environ.setdefault("RAY_TRAIN_ENABLE_PREEMPTION_WATCHER", "0")
# Ray replaces builtins.print for its progress bars unless told not to; tests compare printed output.
os.environ.setdefault("RAY_TQDM_PATCH_PRINT", "0")


@pytest.fixture(scope="session")
def ray_session():
    """A local Ray with 2 CPUs, started once for the whole test session."""
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def one_keyframe_dataset(ray_session, tmp_path_factory):
    """One synthetic keyframe (6 cameras, 64 x 176 shards with LiDAR depth): the ingest output folder, shared
    read-only by the training-loop tests."""
    from sqs.data.ingest import ingest
    from sqs.data.synthetic import write_dataset

    root = tmp_path_factory.mktemp("one-keyframe")
    write_dataset(root / "nuscenes", scenes=1, samples_per_scene=1, image_size=(90, 160))
    ingest(root / "nuscenes", "nuscenes", root / "dataset", image_size=(64, 176), progress=False)
    return root / "dataset"


@pytest.fixture(scope="session")
def one_keyframe_with_occupancy(one_keyframe_dataset):
    """The same keyframe ingested with its SurroundOcc occupancy labels (what the surface measures read)."""
    from sqs.data.ingest import ingest

    source = one_keyframe_dataset.parent / "nuscenes"
    out = one_keyframe_dataset.parent / "dataset-occupancy"
    ingest(source, "nuscenes", out, image_size=(64, 176), progress=False,
           occupancy_root=source / "surroundocc" / "samples")  # fmt: skip
    return out
