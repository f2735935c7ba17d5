"""Kinetics on a stored network of minima and saddles: harmonic rates, first-passage times, committors, the
dominant path and kinetic Monte Carlo. Pure: records in, numbers out; it never imports the store
(``hydra_db.store.harmonic`` reads the records).

* rates.py   -- htst (Vineyard) and overdamped (Langer/Kramers) rates, harmonic populations;
* network.py -- the records, the request checks, the sparse rate matrix;
* solve.py   -- MFPT, committor, reactive flux and dominant path by sparse LU solves (no NGT);
* kmc.py     -- seeded, compiled, bounded KMC;
* pathsample.py -- PATHSAMPLE's min.data / ts.data / points.min / points.ts.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from .kmc import check_kmc, run_kmc
from .network import MinimumData, RateNetwork, SaddleData, build_network, check_model, check_temperature, parse_ids
from .rates import MODELS
from .solve import Solution, solve

__all__ = ["MODELS", "MinimumData", "SaddleData", "RateNetwork", "Solution", "build_network", "solve", "run_kmc",
           "compute_kinetics", "parse_ids", "check_temperature", "check_model", "check_kmc"]

SOLVER = "sparse LU (scipy.sparse.linalg.spsolve) on the embedded jump chain"


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def compute_kinetics(minima: Sequence[MinimumData], saddles: Sequence[SaddleData], *, temperature, source, sink,
                     model: str = "htst", kmc: int | None = None, seed: int = 0,
                     run_id: int | None = None) -> dict[str, Any]:
    """Everything ``hydra-db kinetics`` reports, as JSON-able data. Every input is checked before anything is
    computed (HydraInputError)."""
    if kmc is not None:
        check_kmc(kmc)
    net = build_network(minima, saddles, temperature, source, sink, model, run_id=run_id)
    sol = solve(net)
    out: dict[str, Any] = {
        "run": run_id, "temperature": net.temperature, "model": model,
        "from": [int(net.ids[i]) for i in net.source], "to": [int(net.ids[j]) for j in net.sink],
        "mfpt": _finite(sol.mfpt), "ln_mfpt": sol.ln_mfpt, "rate_ab": _finite(math.exp(-sol.ln_mfpt)),
        "committor": {str(int(m)): float(q) for m, q in zip(net.ids, sol.committor)},
        "dominant_path": {"minima": sol.path_minima, "saddles": sol.path_saddles,
                          "ln_bottleneck_flux": _finite(sol.ln_path_bottleneck),
                          "bottleneck_share": _finite(math.exp(sol.ln_path_bottleneck - sol.ln_total_flux))
                          if math.isfinite(sol.ln_total_flux) and math.isfinite(sol.ln_path_bottleneck) else None},
        "n_minima": net.n, "n_saddles": len(net.crossings), "n_minima_stored": net.n_minima_total,
        "dimension_mismatch": net.dimension_mismatch,
        "solver": SOLVER, "residual": sol.residual,
        "units": "k_B = 1, unit masses; T in epsilon; time in sqrt(m sigma^2/epsilon) (htst) or gamma sigma^2/epsilon, "
                 "gamma = 1 (overdamped)",
    }
    if kmc is not None:
        out["kmc"] = run_kmc(net, kmc, seed, expected_hops_from_a=net.source_mean(sol.hops)).to_dict()
    return out
