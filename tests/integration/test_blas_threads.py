"""One BLAS thread per process (hydra_db.blas): the children of the string pool and explore's worker processes
report one thread for every BLAS/OpenMP pool they have loaded (threadpoolctl), even when the environment
sets no thread count; a child started without the limit is the control that shows the check can fail."""

from __future__ import annotations

import functools
import json
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor

import pytest

from hydra_db.blas import THREAD_ENV_VARS, blas_threads
from hydra_db.engine.hydra import _map
from hydra_db.explore import explore
from hydra_db.params import HSMParams
from hydra_db.store.results import ClimbRecord
from hydra_db.systems import get_system


def _report() -> dict[str, int]:
    import numpy  # noqa: F401  (both BLAS copies loaded, as the engine loads them)
    import scipy.linalg  # noqa: F401

    return blas_threads()


class _ReportingExecutor:
    """Writes the worker process's BLAS thread counts to ``path`` when the worker builds it, then climbs
    nowhere (every string 'not converged', so the run ends after one minimum)."""

    def __init__(self, potential, params, *, path):
        with open(path, "w") as fh:
            json.dump(_report(), fh)

    def climb(self, inp):
        return ClimbRecord(outcome="not_converged", status="not_converged", message="reporting fake", steps=1)

    def descend(self, inp):
        raise AssertionError("no descend task expected")


@pytest.fixture
def no_thread_env(monkeypatch):
    """Children inherit no thread count from the environment: the limit has to come from the code."""
    for var in THREAD_ENV_VARS:
        monkeypatch.delenv(var, raising=False)


def _unlimited_child() -> dict[str, int]:
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(_report).result()


def test_string_pool_children_have_one_blas_thread(no_thread_env):
    control = _unlimited_child()
    assert control, "threadpoolctl sees no BLAS library in a child"
    if (os.cpu_count() or 1) > 1:  # the control: without the limit, BLAS starts a thread per core
        assert max(control.values()) > 1, control
    children = _map(_report, [(), ()], processes=2)  # the pool of hydra_step (climb --processes)
    for threads in children:
        assert set(threads) == set(control)  # the same libraries are loaded...
        assert set(threads.values()) == {1}, threads  # ...each with one thread


def test_explore_worker_process_has_one_blas_thread(no_thread_env, tmp_path):
    path = tmp_path / "threads.json"
    result = explore(f"sqlite:///{tmp_path / 'hydra.db'}", get_system("paper2d"), HSMParams(n_strings=1), workers=1,
                     max_minima=1, executor_factory=functools.partial(_ReportingExecutor, path=str(path)))
    assert result.finished and result.summaries[0].done == 1
    threads = json.loads(path.read_text())
    assert threads and set(threads.values()) == {1}, threads
