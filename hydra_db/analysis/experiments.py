"""The three experiments end to end, from a stored run or from scratch, as JSON-able dicts.

Shared by ``hydra-db analyze``, ``hydra-db tune`` and the service. Each returns the data behind its figure
with the suggested parameter(s) under ``suggested``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import HydraInputError
from ..params import HSMParams
from .basin import basin_radius_analysis
from .distances import MIN_POINTS_PAIRWISE, analyze_pairwise_set, combined_suggestion, state_pairwise_distances
from ..progress import progress_bar
from .saddle_counts import MinimumAttempts, analyze_saddle_counts


def choose(n_items: int, n_max: int | None, seed: int) -> list[int]:
    """Sorted indices of at most ``n_max`` of ``n_items`` items, a seeded uniform sample without replacement."""
    if n_max is None or n_max >= n_items:
        return list(range(n_items))
    if n_max < 1:
        raise HydraInputError(f"the number of minima to analyse must be >= 1, got {n_max}")
    return sorted(np.random.default_rng(seed).choice(n_items, size=n_max, replace=False).tolist())


def pairwise_experiment(potential, minima: Sequence[np.ndarray], saddles: Sequence[np.ndarray],
                        bin_width: float = 0.1, noise_fraction: float = 0.0, min_gap_decades: float = 0.5,
                        progress: bool = False, source: str = "") -> dict:
    """Fig. 4 for minima and for saddles; ``suggested`` = {tol_min, tol_sad, tol}."""
    if len(minima) < MIN_POINTS_PAIRWISE and len(saddles) < MIN_POINTS_PAIRWISE:
        raise HydraInputError(
            f"the pairwise analysis needs at least {MIN_POINTS_PAIRWISE} minima or {MIN_POINTS_PAIRWISE} saddles; "
            f"got {len(minima)} minima and {len(saddles)} saddles")
    sets = []
    for kind, pts in (("minima", minima), ("saddles", saddles)):
        with progress_bar(len(pts), f"pairwise distances ({kind})", enabled=progress and len(pts) >= MIN_POINTS_PAIRWISE) as bar:
            sets.append(analyze_pairwise_set(kind, pts, lambda p: state_pairwise_distances(potential, p, bar),
                                             bin_width, noise_fraction, min_gap_decades))
    suggested = combined_suggestion(sets)
    return {"analysis": "pairwise", "source": source, "sets": [s.to_dict() for s in sets],
            "rule": "tol = 10^(gap upper edge - min(0.5, gap width / 2)); tol = min(tol_min, tol_sad)",
            "suggested": suggested}


def basin_experiment(potential, minima: Sequence[np.ndarray], deltas: Sequence[float], n_directions: int,
                     params: HSMParams, seed: int, processes: int | None = 1, minimum_ids: Sequence | None = None,
                     progress: bool = False, source: str = "", endpoints: list | None = None) -> dict:
    """Fig. 5; ``suggested`` = {dist_ext}. If ``endpoints`` is a list, the minima every converged descent
    reached are appended to it (degenerate copies included, for the pairwise experiment)."""
    a = basin_radius_analysis(potential, list(minima), deltas, n_directions, params, seed, processes,
                              minimum_ids, progress)
    if endpoints is not None:
        endpoints.extend(x for block in a.endpoints for x in block)
    return {"analysis": "basin-radius", "source": source, "tol_min": params.tol_min, "seed": seed, **a.to_dict()}


def saddles_experiment(attempts: Sequence[MinimumAttempts], grid: Sequence[int], source: str = "") -> dict:
    """Figs. 6-8; ``suggested`` = {n_strings}."""
    a = analyze_saddle_counts(attempts, grid)
    return {"analysis": "saddles", "source": source, **a.to_dict()}


def attempts_from_run(run, k_max: int) -> tuple[list[MinimumAttempts], int]:
    """Stored string attempts of the run's minima with at least ``k_max`` attempts, keyed by saddle id;
    also the number of minima with any attempts."""
    saddle_energy = {s.id: s.energy for s in run.saddles}
    minimum_energy = {m.id: m.energy for m in run.minima}
    out = []
    for mid, rows in sorted(run.attempts.items()):
        if len(rows) < k_max or mid not in minimum_energy:
            continue
        keys = [sid if sid is not None and sid in saddle_energy else None for _, sid, _ in rows[:k_max]]
        out.append(MinimumAttempts(mid, minimum_energy[mid], keys,
                                   {k: saddle_energy[k] for k in keys if k is not None}))
    return out, len(run.attempts)
