"""Shared fixtures for the inference tests: fixed seeds and a clean parameter store (the top-level
``tests/conftest.py`` already runs every test single-threaded)."""

from __future__ import annotations

import pyro
import pytest


@pytest.fixture(autouse=True)
def _seed_and_clear_param_store():
    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    yield
