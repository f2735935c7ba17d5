"""Experiment 2 of the paper (Sec. 4.2, Fig. 5): the radial size of the basins, and dist_ext.

Each minimum is displaced by delta along ``n_directions`` random unit directions and descended; the fraction
that returns (identity distance to the minimum at most ``tol_min``) is recorded over a grid of delta. The same
directions are used at every delta of one minimum (common random numbers), so a curve is smooth in delta
and its knee is not moved by sampling noise from one delta to the next.

Perturbations are made the way the strings are extended (``params.extend``), since dist_ext is the length of
that extension and must keep the string's end in the basin:

- ``random``: uniform on the unit sphere of the free DOF of the non-rattler particles;
- ``particle`` (the authors' code, the default): one random free non-rattler particle moved by delta in a
  uniformly random direction.

Rattlers are left out of the identity distance, so a displacement of a rattler is not a displacement of the
state. The end point of every converged descent is kept (``endpoints``): the returning ones are degenerate
copies of the minimum, which the pairwise-distance experiment needs.

The suggested ``dist_ext`` is the knee (Kneedle, :mod:`hydra_db.analysis.knee`) of the mean curve: the delta
beyond which the returning fraction falls fast (the paper's thick red line and dashed line at 0.16).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ..blas import engine_pool
from ..errors import HydraInputError
from ..params import HSMParams
from ..progress import progress_bar
from .knee import check_grid, find_knee

# A mean over fewer than this many basins is not a characteristic radius.
MIN_MINIMA_BASIN = 1


PERTURBATIONS = ("random", "particle")


def perturbation_directions(potential, x_min: np.ndarray, n: int, rng: np.random.Generator,
                            mode: str = "random") -> np.ndarray:
    """(n, ndof) unit vectors over the free DOF of non-rattler particles (zero elsewhere).

    ``random``: uniform on that unit sphere. ``particle``: one uniformly chosen free non-rattler particle,
    uniform direction in its ``dim`` coordinates (the authors' string extension).
    """
    if mode not in PERTURBATIONS:
        raise HydraInputError(f"perturbation mode must be one of {PERTURBATIONS}, got {mode!r}")
    movable = np.zeros(potential.ndof, dtype=bool)
    movable[potential.free_index] = True
    rattlers = np.asarray(potential.rattler_mask(x_min), dtype=bool)
    if rattlers.any():
        movable &= ~np.repeat(rattlers, potential.dim)
    if not movable.any():
        raise HydraInputError("the minimum has no free non-rattler degree of freedom to perturb")
    u = np.zeros((n, potential.ndof))
    if mode == "random":
        u[:, movable] = rng.standard_normal((n, int(movable.sum())))
    else:
        per_particle = movable.reshape(potential.n_particles, potential.dim)
        candidates = np.flatnonzero(per_particle.any(axis=1))
        for k, i in enumerate(rng.choice(candidates, size=n)):
            block = slice(i * potential.dim, (i + 1) * potential.dim)
            u[k, block] = rng.standard_normal(potential.dim) * per_particle[i]
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def _engine_descend(potential, x0, params):
    from ..engine import descend

    return descend(potential, x0, params)


@dataclass
class BasinCurve:
    """Return fractions of one minimum over the delta grid."""

    fraction: np.ndarray  # (n_deltas,)
    n_failed: np.ndarray  # (n_deltas,) descents that did not converge (counted as not returned)
    n_directions: int
    endpoints: np.ndarray | None = None  # (k, ndof) minima reached by converged descents (copies included)


def return_fractions(potential, x_min: np.ndarray, deltas: Sequence[float], n_directions: int, params: HSMParams,
                     seed: int | np.random.SeedSequence | np.random.Generator,
                     descend: Callable | None = None) -> BasinCurve:
    """Fraction of ``x_min + delta u`` (``n_directions`` random unit ``u``) that descend back to ``x_min``."""
    from ..identity import identity_distance

    deltas = check_grid(deltas, "perturbation grid (--deltas)")
    if int(n_directions) < 1:
        raise HydraInputError(f"n_directions must be an integer >= 1, got {n_directions!r}")
    descend = descend or _engine_descend
    rng = np.random.default_rng(seed)
    x_min = np.asarray(x_min, dtype=np.float64)
    u = perturbation_directions(potential, x_min, int(n_directions), rng, params.extend)
    rattlers = potential.rattler_mask(x_min)
    frac = np.empty(deltas.size)
    failed = np.zeros(deltas.size, dtype=np.int64)
    ends = []
    for i, d in enumerate(deltas):
        back = 0
        for k in range(u.shape[0]):
            res = descend(potential, x_min + d * u[k], params)
            if not res.success:
                failed[i] += 1
                continue
            ends.append(np.asarray(res.x, dtype=np.float64))
            back += identity_distance(potential, res.x, x_min, rattlers_b=rattlers) <= params.tol_min
        frac[i] = back / u.shape[0]
    endpoints = np.array(ends).reshape(len(ends), potential.ndof)
    return BasinCurve(frac, failed, int(n_directions), endpoints)


def _curve_task(args):
    potential, x_min, deltas, n_directions, params_dict, seed_seq = args
    return return_fractions(potential, x_min, deltas, n_directions, HSMParams.from_dict(params_dict), seed_seq)


@dataclass
class BasinRadiusAnalysis:
    deltas: np.ndarray
    minima: list  # ids (or indices) of the minima analysed
    fraction: np.ndarray  # (n_minima, n_deltas)
    n_failed: np.ndarray  # (n_minima, n_deltas)
    n_directions: int
    mean: np.ndarray  # (n_deltas,)
    knee_index: int | None
    knees: list  # per-minimum knee delta (None when its curve does not fall)
    message: str
    perturbation: str = "random"
    endpoints: list | None = None  # per minimum: (k, ndof) minima reached (not in the JSON)

    @property
    def dist_ext(self) -> float | None:
        return None if self.knee_index is None else float(np.round(self.deltas[self.knee_index], 12))

    def suggested(self) -> dict:
        return {} if self.dist_ext is None else {"dist_ext": self.dist_ext}

    def to_dict(self) -> dict:
        return {
            "deltas": self.deltas.tolist(), "minima": [m if isinstance(m, (int, str)) else repr(m) for m in self.minima],
            "n_directions": self.n_directions, "fraction": self.fraction.tolist(), "n_failed": self.n_failed.tolist(),
            "mean_fraction": self.mean.tolist(), "knee_per_minimum": self.knees,
            "all_return_at_knee": None if self.knee_index is None else int(np.sum(self.fraction[:, self.knee_index] >= 1.0)),
            "perturbation": self.perturbation, "message": self.message, "suggested": self.suggested(),
        }


def analyze_basin_curves(deltas, fraction, n_failed=None, minima=None, n_directions: int = 0) -> BasinRadiusAnalysis:
    """Mean curve, knees and the suggested dist_ext from per-minimum return fractions (n_minima, n_deltas)."""
    deltas = check_grid(deltas, "perturbation grid (--deltas)", min_size=3)
    fraction = np.atleast_2d(np.asarray(fraction, dtype=np.float64))
    if fraction.shape[1] != deltas.size:
        raise HydraInputError(f"fraction must have {deltas.size} columns (one per delta), got {fraction.shape}")
    mean = fraction.mean(axis=0)
    knee = find_knee(deltas, mean)
    knees = []
    for row in fraction:
        k = find_knee(deltas, row)
        knees.append(None if k is None else float(np.round(deltas[k], 12)))
    if knee is None:
        message = ("the mean return fraction does not fall over the grid: extend --deltas to larger perturbations")
    else:
        message = (f"mean return fraction {mean[knee]:.2f} at the knee delta={deltas[knee]:.4g}; "
                   f"beyond it the fraction falls to {mean[-1]:.2f} at delta={deltas[-1]:.4g}")
    return BasinRadiusAnalysis(
        deltas=deltas, minima=list(range(fraction.shape[0])) if minima is None else list(minima), fraction=fraction,
        n_failed=np.zeros_like(fraction, dtype=np.int64) if n_failed is None else np.asarray(n_failed),
        n_directions=n_directions, mean=mean, knee_index=knee, knees=knees, message=message)


def basin_radius_analysis(potential, minima: Sequence[np.ndarray], deltas: Sequence[float], n_directions: int,
                          params: HSMParams, seed: int, processes: int | None = 1, minimum_ids: Sequence | None = None,
                          progress: bool = False, descend: Callable | None = None) -> BasinRadiusAnalysis:
    """Return-fraction curves of every minimum (in parallel over processes) and the suggested dist_ext.

    Each minimum gets its own child of ``SeedSequence(seed)``, so the result does not depend on ``processes``.
    ``descend(potential, x0, params) -> result with .x, .success`` replaces the engine's descent (for
    reference flows in tests); with it the work runs in this process.
    """
    deltas = check_grid(deltas, "perturbation grid (--deltas)", min_size=3)
    if len(minima) < MIN_MINIMA_BASIN:
        raise HydraInputError(f"the basin-radius analysis needs at least {MIN_MINIMA_BASIN} minimum; got {len(minima)}")
    seeds = np.random.SeedSequence(seed).spawn(len(minima))
    tasks = [(potential, np.asarray(x, dtype=np.float64), deltas, n_directions, params.to_dict(), s)
             for x, s in zip(minima, seeds)]
    processes = resolve_processes(processes, len(tasks))
    with progress_bar(len(tasks), "basin radius (minima)", enabled=progress) as bar:
        if processes == 1 or descend is not None:
            curves = []
            for t in tasks:
                curves.append(return_fractions(t[0], t[1], t[2], t[3], params, t[5], descend))
                bar.update()
        else:
            curves = run_pool(_curve_task, tasks, processes, bar)
    out = analyze_basin_curves(deltas, np.array([c.fraction for c in curves]), np.array([c.n_failed for c in curves]),
                               minimum_ids, n_directions)
    out.perturbation = params.extend
    out.endpoints = [c.endpoints for c in curves]
    return out


def resolve_processes(processes: int | None, n_tasks: int) -> int:
    """None -> every core (at most one per task); an explicit count must be >= 1."""
    if processes is None:
        processes = os.cpu_count() or 1
    if int(processes) < 1:
        raise HydraInputError(f"processes must be an integer >= 1, got {processes!r}")
    return max(1, min(int(processes), n_tasks))


def run_pool(fn, tasks: list, processes: int, bar: tqdm | None = None) -> list:
    """``[fn(t) for t in tasks]`` on a spawn process pool, results in task order."""
    results: list = [None] * len(tasks)
    with engine_pool(processes) as pool:
        futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
        from concurrent.futures import as_completed

        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if bar is not None:
                bar.update()
    return results
