"""Test setup: one variant for the whole session (llvm_ad_rgb unless $DRNERF_VARIANT says)."""
import os

import numpy as np
import pytest

import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)
from drnerf.backend import set_variant

VARIANT = set_variant()


@pytest.fixture
def rng():
    """A seeded numpy generator, the same in every test."""
    return np.random.default_rng(12345)


def pytest_report_header(config):
    return f"drnerf variant: {VARIANT}; DRNERF_VARIANT={os.environ.get('DRNERF_VARIANT')}"


@pytest.fixture(autouse=True)
def restore_expand_threshold():
    """Every test leaves Dr.Jit's global expand threshold as it found it (building a hash-grid
    field raises it: drnerf.backend.ensure_expand_threshold)."""
    import drjit as dr

    before = dr.expand_threshold()
    yield
    dr.set_expand_threshold(before)


@pytest.fixture
def one_thread():
    """One Dr.Jit thread for the test (floating-point sums in a fixed order, so two runs are
    bitwise equal), then the previous count restored."""
    import drjit as dr

    before = dr.thread_count()
    dr.set_thread_count(1)
    yield
    dr.set_thread_count(before)
