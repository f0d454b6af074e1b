"""One ``concurrent.futures.Executor`` interface over a local process pool and a Dask cluster.

``executor(None)`` is a local process pool (spawned workers: forking a process that already runs
OpenCV / numba threads can deadlock); ``executor("dask://HOST:PORT")`` attaches to a running Dask
scheduler (``DASK_SCHEDULER_ADDRESS`` does the same when no spec is given); ``executor("dask")``
starts a local Dask cluster, which is what the tests use. The workers must have flightfuse installed.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import Executor, ProcessPoolExecutor

from pipeline.errors import ConfigError


def usable_cpus() -> int:
    """The cores this process may run on: its CPU affinity where the OS has one (``taskset``, a
    container's cpuset), which ``os.cpu_count()`` ignores; so a job pinned to one core starts one
    worker, not one per core of the machine."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def describe(spec: str | None) -> str:
    spec = spec or os.environ.get("DASK_SCHEDULER_ADDRESS")
    if not spec or spec == "local":
        return "local process pool"
    return "local Dask cluster" if spec in ("dask", "dask://local") else f"Dask scheduler {spec}"


@contextlib.contextmanager
def executor(spec: str | None = None, workers: int | None = None) -> Iterator[Executor]:
    spec = spec or os.environ.get("DASK_SCHEDULER_ADDRESS") or "local"
    if spec == "local":
        with ProcessPoolExecutor(max_workers=workers or usable_cpus(),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            yield pool
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - distributed is a dependency
        raise ConfigError("the Dask executor needs the 'distributed' package") from None
    if spec in ("dask", "dask://local"):
        import logging

        # A failed flight is reported by the caller in one line; the workers' own tracebacks are noise.
        cluster = LocalCluster(n_workers=workers or usable_cpus(), threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.CRITICAL)
        client = Client(cluster)
    else:
        address = spec.removeprefix("dask://")
        if "://" not in address:
            address = "tcp://" + address
        try:
            client = Client(address, timeout="10s")
            cluster = None
        except OSError as exc:
            raise ConfigError(f"cannot reach the Dask scheduler at {address} ({exc})") from None
    try:
        yield client.get_executor()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
