"""Test-suite settings: OpenMP threads sleep instead of spinning (set before torch starts its pool) and
every test runs torch single-threaded; the tensors here are tiny and the CI machine has 2 shared cores
(spin-waiting threads made a 2-thread forward+backward ~200x slower under load)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _single_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
