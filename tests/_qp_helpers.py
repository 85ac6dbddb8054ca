"""Helpers of the QP tests (`tests/test_qp.py`, `tests/test_qp_compiled.py`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """These batches are small: run them on one thread. (On the 2-core VM this was written on, waking the
    second OpenMP thread can stall for milliseconds per operation and made tests/test_qp.py 8x slower.)
    Autouse in every module that imports it."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def rel_err(z: torch.Tensor, z_ref: np.ndarray) -> np.ndarray:
    """Per instance `max|z − z_ref| / (1 + max|z_ref|)` (relative for large solutions, absolute for small)."""
    zn = z.detach().cpu().double().numpy()
    return np.abs(zn - z_ref).max(-1) / (1.0 + np.abs(z_ref).max(-1))
