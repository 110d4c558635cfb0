"""Shared test fixtures, and the tests' own evaluation cache."""

import contextlib
import tempfile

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


CACHE = pytest.StashKey[tuple]()
"""The tests' evaluation cache: its temporary directory, and the patch that names it."""


def pytest_configure(config):
    """Every test's evaluation cache is a temporary directory (``UGVLEARN_CACHE``), never the
    user's (``plumbing.cachedir``): the commands the tests run cache results there, and so do
    the worker processes and subprocesses they start (they inherit the environment). It is
    set before any fixture runs (module fixtures train and evaluate too) and removed at the
    end."""
    directory = tempfile.TemporaryDirectory(prefix="ugvlearn-cache-", ignore_cleanup_errors=True)
    patch = pytest.MonkeyPatch()
    patch.setenv("UGVLEARN_CACHE", directory.name)
    config.stash[CACHE] = (directory, patch)


def pytest_unconfigure(config):
    directory, patch = config.stash[CACHE]
    patch.undo()
    directory.cleanup()
