"""Per-clip jobs of a stage: in this process, in local worker processes, or on a Ray cluster.

Every stage's job is a top-level function of one picklable argument that writes its own cache
file, so the three ways to run are interchangeable and a killed run resumes from the caches.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Callable

from tqdm import tqdm


def run_jobs(function: Callable, jobs: list, *, workers: int = 1, desc: str, unit: str = "clip",
             progress: bool = True, ray_address: str | None = None) -> None:
    if ray_address is not None and jobs:
        _run_on_ray(function, jobs, desc, unit, progress, ray_address)
    elif workers > 1 and len(jobs) > 1:
        import multiprocessing

        # spawn, not fork: MuJoCo and torch state must not be shared with the children.
        with _workers_stop_with_this_process(), multiprocessing.get_context("spawn").Pool(workers) as pool:
            for _ in tqdm(pool.imap_unordered(function, jobs), total=len(jobs), desc=desc, unit=unit, disable=not progress):
                pass
    else:
        for job in tqdm(jobs, desc=desc, unit=unit, disable=not progress):
            function(job)


@contextlib.contextmanager
def _workers_stop_with_this_process():
    """SIGTERM (``kill``, ``pkill``) raises SystemExit here while the pool runs, so the pool's
    ``with`` terminates its workers. By default the signal kills this process alone and its
    workers go on computing their clips, writing into the work folder a run started later reads."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_on_ray(function: Callable, jobs: list, desc: str, unit: str, progress: bool, address: str) -> None:
    """Each job a Ray task (one CPU, single-threaded BLAS) on the cluster at ``address``
    (``auto``, ``ray://host:10001`` or ``local`` for a one-machine cluster). Jobs write their own
    cache files, so the cluster's workers must see the work folder (a shared file system)."""
    try:
        import ray
    except ImportError as error:
        raise RuntimeError("--ray needs the ray package: pip install 'ray>=2.9'") from error
    ray.init(address=None if address == "local" else address, ignore_reinit_error=True,
             runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1"}})
    task = ray.remote(num_cpus=1)(function)
    pending = [task.remote(job) for job in jobs]
    with tqdm(total=len(pending), desc=f"{desc} (ray)", unit=unit, disable=not progress) as bar:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            ray.get(done)
            bar.update(len(done))
