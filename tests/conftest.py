"""Shared test fixtures."""

import contextlib

import pytest


@pytest.fixture(scope="module")
def one_blas_thread():
    """Run a module's tests with one BLAS thread: on tiny matrices OpenBLAS threads only
    compete for the CPU (needs threadpoolctl, a test extra; without it nothing changes)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        limit = contextlib.nullcontext()
    else:
        limit = threadpool_limits(1, user_api="blas")
    with limit:
        yield
