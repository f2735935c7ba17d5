"""`hydra-db tune`: the paper's iterative parameter choice (Sec. 4, "In our experience ... an iterative approach").

One round:
1. a short, conservative run: breadth-first Hydra steps until ``n_minima`` minima are known, with the
   uniqueness tolerance lowered to ``min(tol, CONSERVATIVE_TOL)`` so degenerate copies are not merged before
   the pairwise experiment has seen them;
2. ``max(grid)`` climbing strings from each of those minima (raw outcomes kept);
3. the three experiments on that sample: the basin radius (dist_ext); pairwise distances (tol) of the minima
   (with the end points of the basin-radius descents, i.e. degenerate copies) and of every converged
   string's saddle; distinct saddles against strings sent (n_strings);
4. the suggestions replace tol / tol_min / tol_sad, dist_ext and n_strings for the next round.

The parameter file is ``{"params": {...}, "tune": {...}}``; ``HSMParams.from_file`` (and so
``hydra-db explore --params FILE``) reads its ``params``.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from ..errors import HydraInputError
from ..params import HSMParams
from .experiments import basin_experiment, choose, pairwise_experiment, saddles_experiment
from .report import write_basin, write_json, write_pairwise, write_saddles
from .sampling import climb_from_minima, explore_minima

CONSERVATIVE_TOL = 1e-3
# At most this many basin-radius descent end points join the minima of the pairwise experiment.
MAX_ENDPOINTS = 1500


def _round_tol(tol: float) -> float:
    """Down to one significant digit (1e-2, 3e-3...): a parameter a person can read and compare."""
    e = math.floor(math.log10(tol))
    return float(math.floor(tol / 10**e) * 10**e)


def suggested_params(params: HSMParams, pairwise: dict, basin: dict, saddles: dict) -> tuple[HSMParams, dict]:
    changes: dict = {}
    pw = pairwise["suggested"]
    if "tol" in pw:
        changes["tol"] = _round_tol(pw["tol"])
        changes["tol_min"] = _round_tol(pw.get("tol_min", pw["tol"]))
        changes["tol_sad"] = _round_tol(pw.get("tol_sad", pw["tol"]))
    if "dist_ext" in basin["suggested"]:
        changes["dist_ext"] = float(basin["suggested"]["dist_ext"])
    if "n_strings" in saddles["suggested"]:
        changes["n_strings"] = int(saddles["suggested"]["n_strings"])
    return params.replace(**changes), changes


def tune(system, params: HSMParams, out_dir: str, n_minima: int = 4, grid=(10, 20, 30, 40), deltas=None,
         n_directions: int = 16, rounds: int = 1, seed: int = 0, processes: int | None = None,
         progress: bool = False) -> dict:
    """Run the rounds; write the figures and JSON of the last round and ``out_dir/params.json``."""
    if int(rounds) < 1:
        raise HydraInputError(f"--rounds must be an integer >= 1, got {rounds!r}")
    if int(n_minima) < 2:
        raise HydraInputError(f"--n-minima must be >= 2 (the saddle counts need 2 minima), got {n_minima!r}")
    deltas = np.linspace(0.02, 0.4, 20) if deltas is None else np.asarray(deltas, dtype=float)
    grid = np.asarray(grid, dtype=int)
    log: list[str] = []
    history = []
    current = params
    for r in range(int(rounds)):
        t0 = time.perf_counter()
        tol_c = min(current.tol, CONSERVATIVE_TOL)
        conservative = current.replace(tol=tol_c, tol_min=min(current.tol_min, tol_c), tol_sad=min(current.tol_sad, tol_c))
        rseed = int(np.random.SeedSequence([seed, r]).generate_state(1)[0])
        ex = explore_minima(system, conservative, n_minima, rseed, progress=progress)
        minima = ex.minima[:n_minima]
        if len(minima) < 2:
            raise HydraInputError(f"the short run found {len(minima)} minimum; the experiments need at least 2 "
                                  "(try a larger dist_ext or more strings)")
        sample = climb_from_minima(system.potential, minima, int(grid[-1]), conservative, rseed, processes,
                                   progress=progress)
        ends: list = []
        basin = basin_experiment(system.potential, minima, deltas, n_directions, conservative, rseed, processes,
                                 progress=progress, source=f"tune round {r + 1}", endpoints=ends)
        # minima: the short run's distinct minima plus a sample of the basin-radius descents' end points
        # (copies of the minima, and the neighbours a long kick reached)
        pick = choose(len(ends), MAX_ENDPOINTS, rseed)
        pair_minima = list(ex.minima) + [ends[i] for i in pick]
        pairwise = pairwise_experiment(system.potential, pair_minima, sample.raw_saddles(), progress=progress,
                                       source=f"tune round {r + 1}: {len(ex.minima)} minima + {len(pick)} descent "
                                              f"end points, {len(sample.raw_saddles())} converged strings' saddles")
        saddles = saddles_experiment(sample.attempts, grid, source=f"tune round {r + 1}")
        current, changes = suggested_params(current, pairwise, basin, saddles)
        wall = time.perf_counter() - t0
        log.append(f"round {r + 1}: {len(ex.minima)} minima, {sum(len(c) for c in sample.climbs)} strings, "
                   f"{wall:.1f} s -> {changes}")
        history.append({"round": r + 1, "wall_s": wall, "n_minima": len(ex.minima), "changes": changes,
                        "pairwise": pairwise["suggested"], "basin_radius": basin["suggested"],
                        "saddles": saddles["suggested"], "n_strings_half_efficiency": saddles["n_strings_half_efficiency"],
                        "barrier_plateau_strings": saddles["barrier_plateau_strings"]})
    os.makedirs(out_dir, exist_ok=True)
    write_pairwise(pairwise, out_dir)
    write_basin(basin, out_dir)
    write_saddles(saddles, out_dir)
    params_file = os.path.join(out_dir, "params.json")
    write_json({"params": current.to_dict(), "tune": {"system": system.name, "seed": seed, "rounds": history}},
               params_file)
    HSMParams.from_file(params_file)  # the file must load as it will in `explore --params`
    suggested = {k: getattr(current, k) for k in ("tol", "tol_min", "tol_sad", "dist_ext", "n_strings")}
    write_json({"analysis": "tune", "suggested": suggested, "rounds": history}, os.path.join(out_dir, "tune.json"))
    return {"suggested": suggested, "params": current, "params_file": params_file, "rounds": history, "log": log}
