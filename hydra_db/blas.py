"""One BLAS thread per process.

Every engine process (a queue worker, a process of ``explore``, a child of the string pool, a ``hydra-db``
command, a benchmark) calls :func:`one_blas_thread` before its numerical work. OpenBLAS and MKL otherwise start
one thread per core in every process, and several such processes on one machine fight over the cores inside
the dense eigensolvers: on this 2-core machine a N = 256 climb took 321 s instead of 31 s while another
process was busy, and ``explore --workers 2`` at N = 64 took 1.8x as long (issue 10). Parallelism comes from
processes (workers, the string pool, job-array elements), one per core, each with one BLAS thread.

The limit is applied twice: through threadpoolctl to the BLAS/OpenMP libraries already loaded (numpy's and
scipy's own OpenBLAS copies are loaded first, so both are reached), and through the environment variables
that libraries loaded later and child processes read at start-up. :func:`engine_pool` is the spawn process pool
whose children do this before their first task.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

# Read by OpenMP runtimes, OpenBLAS, MKL, BLIS, Apple Accelerate and numexpr when they start.
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def one_blas_thread() -> None:
    """Limit every BLAS and OpenMP thread pool of this process, and of processes it starts, to one thread.

    Idempotent; the first call costs the scipy.linalg import (~0.5 s here), later ones well under 1 ms."""
    for var in THREAD_ENV_VARS:
        os.environ[var] = "1"
    import numpy  # noqa: F401  (load numpy's BLAS...)
    import scipy.linalg  # noqa: F401  (...and scipy's, a separate copy, so the limit reaches both)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)


def engine_pool(processes: int) -> ProcessPoolExecutor:
    """A spawn process pool of ``processes`` children, each limited to one BLAS thread before its first task
    (spawn: a fresh interpreter that inherits no BLAS threads or database connections from the parent)."""
    return ProcessPoolExecutor(max_workers=processes, mp_context=multiprocessing.get_context("spawn"),
                               initializer=one_blas_thread)


def blas_threads() -> dict[str, int]:
    """``{library file: threads}`` for every BLAS/OpenMP pool loaded in this process (for tests and reports)."""
    from threadpoolctl import threadpool_info

    return {info["filepath"]: int(info["num_threads"]) for info in threadpool_info()}
