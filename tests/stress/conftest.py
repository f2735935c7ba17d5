"""Shared checks of the numerical stress suite (tests/stress).

Every test here is marked ``stress``; the slowest are also ``slow`` (left out by ``-m "not slow"``).

A compiled (numba) loop cannot be interrupted by pytest-timeout's signal method, and its thread method kills
the whole session; so a case that might not return runs in a spawned child process (:func:`run_isolated`),
which is killed (by its own pid) when it overruns, and the test fails with "did not finish".
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import queue as queue_mod

import numpy as np
import pytest

from hydra_db.engine.scales import gradient_tolerance
from hydra_db.engine import Status


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "tests/stress/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.stress)


# -- finite everywhere ---------------------------------------------------------------------------------
# Fields in which the engine writes a non-finite value (NaN or inf) as "not measured": the link distance of a
# string whose link was never checked (``linked`` is then False). Listed here so any other NaN/inf fails.
NOT_MEASURED = ("link_distance",)


def assert_finite_result(result, where: str | None = None) -> None:
    """No NaN/inf in any numeric field of an engine result: arrays, floats, nested results, dicts and lists."""
    bad: list[str] = []
    _collect_nonfinite(result, where or type(result).__name__, bad)
    assert not bad, f"non-finite values in {bad[:8]}"


def _collect_nonfinite(value, where: str, bad: list) -> None:
    import dataclasses

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if f.name in NOT_MEASURED and not getattr(value, "linked", True) and not math.isfinite(float(v)):
                continue
            _collect_nonfinite(v, f"{where}.{f.name}", bad)
    elif isinstance(value, np.ndarray):
        if value.dtype.kind in "fc" and not np.all(np.isfinite(value)):
            bad.append(where)
    elif isinstance(value, dict):
        for k, v in value.items():
            _collect_nonfinite(v, f"{where}[{k!r}]", bad)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _collect_nonfinite(v, f"{where}[{i}]", bad)
    elif isinstance(value, (float, np.floating)) and not math.isfinite(float(value)):
        bad.append(where)


def assert_climb_sane(potential, x_min, c, params) -> None:
    """A climb finished with a known status and a reason; every number is finite; a success is a verified,
    linked index-1 saddle whose gradient is within tolerance (fast: refine_tol; paper: the Newton-polished
    saddle, index 1, lies within tol_sad of the stopping point)."""
    from hydra_db.engine import verify

    assert c.status in Status.ALL, c.status
    assert isinstance(c.message, str) and c.message.strip(), "every outcome carries a reason"
    assert_finite_result(c)
    assert c.steps >= 0 and c.grad_calls >= 0 and c.wall_s >= 0
    if not c.success:
        return
    assert c.linked and c.n_negative == 1
    assert math.isfinite(c.energy) and math.isfinite(c.grad_max)
    ver = verify(potential, c.saddle, 1)
    assert ver.ok and ver.n_negative == 1, ver.message
    if params.method == "fast":
        assert c.grad_max <= 10 * gradient_tolerance(potential, params), c.grad_max
    else:
        polished = polish(potential, c.saddle)
        assert polished["index"] == 1 and polished["grad_max"] <= 1e-10
        assert polished["distance"] <= params.tol_sad, polished


def polish(potential, x, max_iter: int = 40) -> dict:
    """Newton on the free DOF (zero modes left out) to machine precision: the true saddle near x."""
    free = potential.free_index
    y = np.array(x, dtype=np.float64)
    g = potential.gradient(y)[free]
    for _ in range(max_iter):
        if np.max(np.abs(g)) <= 1e-13:
            break
        lam, V = np.linalg.eigh(potential.hessian(y))
        keep = np.abs(lam) > 1e-9 * max(1.0, np.max(np.abs(lam)))
        y[free] -= V[:, keep] @ ((V[:, keep].T @ g) / lam[keep])
        g = potential.gradient(y)[free]
    lam = np.linalg.eigvalsh(potential.hessian(y))
    return {"x": y, "grad_max": float(np.max(np.abs(g))),
            "index": int(np.count_nonzero(lam < -1e-9 * max(1.0, np.max(np.abs(lam))))),
            "distance": float(np.linalg.norm(potential.displacement(y, x)))}


# -- systems -------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def minimum_of(name: str, **options):
    """(system, descent result) of a named system's start, cached for the session."""
    from hydra_db.engine import descend
    from hydra_db.params import HSMParams
    from hydra_db.systems import get_system

    system = get_system(name, **options)
    return system, descend(system.potential, system.start, HSMParams())


@pytest.fixture(scope="session")
def paper24_min():
    system, m = minimum_of("paper24")
    assert m.success, m.message
    return system.potential, m.x


# -- isolation ------------------------------------------------------------------------------------------------
def _child(target, args, out):
    try:
        out.put(("ok", target(*args)))
    except BaseException as exc:  # report any failure to the parent, which re-raises it as a test failure
        out.put(("error", f"{type(exc).__name__}: {exc}"))


def run_isolated(target, args=(), timeout: float = 60.0):
    """Run ``target(*args)`` (a module-level function returning picklable data) in a spawned process; fail the
    test if it does not return within ``timeout`` seconds (the child is killed)."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_child, args=(target, args, out), daemon=True)
    proc.start()
    try:
        kind, value = out.get(timeout=timeout)
    except queue_mod.Empty:
        proc.kill()
        proc.join(5)
        pytest.fail(f"{getattr(target, '__name__', target)}{args!r:.120} did not finish in {timeout:.0f} s")
    proc.join(10)
    if kind == "error":
        pytest.fail(f"{target.__name__} raised in the child: {value}")
    return value
