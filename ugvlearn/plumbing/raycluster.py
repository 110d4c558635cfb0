"""Ray, the optional engine behind ``ugvlearn sweep`` and ``ugvlearn evaluate --backend ray``:
importing it with a clear message when it is missing, joining a cluster or starting a local
instance, and the environment every task runs in. Nothing else in the package imports Ray
(``pip install -e '.[cluster]'`` installs it).

Read :func:`connect_ray` first.
"""

from __future__ import annotations

import logging
import os


class RayMissing(Exception):
    """Ray is not installed."""



def import_ray(command: str = "ugvlearn sweep"):
    """The ``ray`` module, or RayMissing saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayMissing(f"{command} needs Ray: pip install -e '.[cluster]'") from None
    return ray


def connect_ray(address: str | None = None):
    """Ray, initialised once: the cluster at ``address`` (or ``RAY_ADDRESS``), else a local
    instance with every CPU of this machine; quiet, no dashboard.

    Ray's token authentication (on unless ``RAY_AUTH_MODE=disabled``, in Ray 2.61) is Ray's
    business: a local instance creates ``~/.ray/auth_token`` if no token exists ("Generated
    new authentication token"), and joining a cluster needs the head's token on this machine
    (``ray get-auth-token`` there)."""
    ray = import_ray()
    if ray.is_initialized():               # a test's instance, or inside a task
        return ray
    quiet = {"include_dashboard": False, "logging_level": logging.WARNING,
             "log_to_driver": False}
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, **quiet)
    else:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
            os.cpu_count()
        ray.init(num_cpus=cpus, **quiet)
    return ray


def worker_runtime_env() -> dict:
    """The environment of every task: one BLAS thread, and this process's ``ugvlearn`` on the
    path first when it comes from a source tree (not site-packages), so that the workers run
    the same code as the driver."""
    import ugvlearn

    env = {"OPENBLAS_NUM_THREADS": "1"}
    source = os.path.dirname(os.path.dirname(os.path.abspath(ugvlearn.__file__)))
    if os.path.basename(source) not in ("site-packages", "dist-packages"):
        env["PYTHONPATH"] = os.pathsep.join(p for p in (source, os.environ.get("PYTHONPATH"))
                                            if p)
    return {"env_vars": env}


def worker_info() -> dict:
    """What a task sees: its ``ugvlearn``, BLAS threads and environment (for checks)."""
    import ugvlearn

    info = {"ugvlearn": ugvlearn.__file__, "pid": os.getpid(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}
    import numpy  # noqa: F401  (loads the BLAS library threadpoolctl reports on)

    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover
        return info
    info["blas_threads"] = [p["num_threads"] for p in threadpool_info()
                            if p["user_api"] == "blas"]
    return info
