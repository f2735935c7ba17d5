"""One Hydra step without a database (Algorithm 1, lines 6-30 for one minimum).

n_strings climbs from x_min (seeds derived from ``seed`` and the string index with numpy's SeedSequence, so
results do not depend on scheduling), saddles deduplicated by the identity rule with tol_sad
(``identity.identity_verdict``, the store's rule: distance, and in ``fast`` mode energy within the states'
accuracy and contact network; first string wins), one descent from each unique saddle, minima deduplicated
the same way with tol_min (minima[0] = x_min).
"""

from __future__ import annotations

import os
import time

import numpy as np

from ..blas import engine_pool
from ..identity import CriticalPoint, first_same, strict_identity
from .climbing import as_rng, climb
from .descent import check_positions, descend_from_saddle
from .results import HydraStepResult, Status, StringRecord
from .verification import free_grad_max

# Below this many expected CPU-seconds of climbing, a process pool (spawn + numba compile, ~2-4 s per worker)
# costs more than it saves; the fast method climbs in milliseconds, so it runs serially unless asked.
POOL_MIN_SECONDS = 8.0
PAPER_SECONDS_PER_STRING = 1.0


def string_seed(seed: int, index: int) -> int:
    """Deterministic 32-bit seed of string ``index`` of a step seeded with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0])


def _auto_processes(params, n_tasks: int) -> int:
    cpus = os.cpu_count() or 1
    if params.method != "paper" or n_tasks * PAPER_SECONDS_PER_STRING < POOL_MIN_SECONDS:
        return 1
    return max(1, min(cpus, n_tasks))


def _map(fn, arg_lists, processes: int):
    if processes <= 1 or len(arg_lists) <= 1:
        return [fn(*a) for a in arg_lists]
    with engine_pool(processes) as pool:
        futures = [pool.submit(fn, *a) for a in arg_lists]
        return [f.result() for f in futures]


def hydra_step(potential, x_min, params, seed, processes: int | None = None) -> HydraStepResult:
    """Climb ``params.n_strings`` strings from ``x_min``, dedupe saddles, descend from each, dedupe minima.

    ``potential`` may also be a System (its ``.potential`` is used). ``processes=None`` picks a pool only when the
    work pays for the start-up; pass 1 to force serial execution."""
    potential = getattr(potential, "potential", potential)
    params.validate()
    x_min = check_positions(potential, x_min, "x_min")
    _, seed_int = as_rng(seed)
    if seed_int is None:
        seed_int = 0
    if processes is not None and (isinstance(processes, bool) or not isinstance(processes, int) or processes < 1):
        from ..errors import HydraInputError

        raise HydraInputError(f"processes must be an integer >= 1 or None, got {processes!r}")
    t0 = time.perf_counter()
    n = params.n_strings
    seeds = [string_seed(seed_int, i) for i in range(n)]
    nproc = _auto_processes(params, n) if processes is None else processes
    climbs = _map(climb, [(potential, x_min, params, s) for s in seeds], nproc)

    strict = strict_identity(params.method)
    saddles: list[dict] = []
    saddle_points: list[CriticalPoint] = []
    records: list[StringRecord] = []
    grad_calls = 0
    for i, c in enumerate(climbs):
        grad_calls += c.grad_calls
        k = None
        if c.success:
            point = CriticalPoint.of(c.saddle, c.energy, c.grad_max, c.eigenvalues, c.n_zero, measure=True)
            k = first_same(potential, point, saddle_points, params.tol_sad, strict)
            if k is not None:
                saddles[k]["n_strings"] += 1
            else:
                k = len(saddles)
                saddle_points.append(point)
                saddles.append({
                    "energy": c.energy, "coords": potential.wrap(c.saddle), "n_negative": c.n_negative,
                    "n_zero": c.n_zero, "grad_max": c.grad_max, "linked": c.linked, "minima": [0, None],
                    "string": i, "n_strings": 1, "climb_path": c.path, "climb_energies": c.path_energies,
                    "unstable_mode": c.unstable_mode, "_saddle_raw": c.saddle,
                })
        records.append(StringRecord(i, seeds[i], c.status, c.message, k, c.energy if c.success else None, c.steps,
                                    c.grad_calls, c.wall_s))

    descents = _map(descend_from_saddle,
                    [(potential, s["_saddle_raw"], x_min, params, s["unstable_mode"]) for s in saddles],
                    nproc if len(saddles) * PAPER_SECONDS_PER_STRING >= POOL_MIN_SECONDS else 1)
    e0, g0 = potential.energy_gradient(x_min)
    minima = [{"energy": float(e0), "coords": potential.wrap(x_min), "grad_max": free_grad_max(potential, g0),
               "status": Status.CONVERGED}]
    # (a curvature not among a state's stored eigenvalues, as x_min's, is measured only when a pair within tol
    # needs it)
    minimum_points = [CriticalPoint(np.asarray(x_min, dtype=np.float64), float(e0), grad_max=minima[0]["grad_max"],
                                    measure=True)]
    for s, d in zip(saddles, descents):
        grad_calls += d.grad_calls
        s.pop("_saddle_raw")
        s["descent_status"] = d.status
        s["descent_path"] = d.path
        s["descent_energies"] = d.path_energies
        if d.status != Status.CONVERGED:
            continue
        point = CriticalPoint.of(d.minimum, d.energy, d.grad_max, d.eigenvalues, d.n_zero, measure=True)
        j = first_same(potential, point, minimum_points, params.tol_min, strict)
        if j is not None:
            s["minima"] = [0, j]
        else:
            s["minima"] = [0, len(minima)]
            minimum_points.append(point)
            minima.append({"energy": d.energy, "coords": potential.wrap(d.minimum), "grad_max": d.grad_max,
                           "n_negative": d.n_negative, "n_zero": d.n_zero, "status": d.status})
    n_ok = sum(r.status == Status.CONVERGED for r in records)
    message = (f"{n_ok}/{n} strings reached linked index-1 saddles; {len(saddles)} unique saddles, "
               f"{len(minima) - 1} new minima")
    status = Status.CONVERGED if saddles else Status.NOT_CONVERGED
    return HydraStepResult(status, message, minima, saddles, records, time.perf_counter() - t0, grad_calls)
