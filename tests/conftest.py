import os

import pytest
import torch

# Under pytest-xdist (`-n auto` in pyproject.toml) the workers share the cores: give each an equal share of
# intra-op threads, and the same to the `train.py` subprocesses its tests start (they read OMP_NUM_THREADS).
# These tests run small batches, for which one thread per process is the fast setting (tests/test_qp.py).
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    _THREADS = max(1, (os.cpu_count() or 1) // _WORKERS)
    os.environ["OMP_NUM_THREADS"] = str(_THREADS)
    torch.set_num_threads(_THREADS)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
