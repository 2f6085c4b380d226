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
