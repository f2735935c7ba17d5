"""Kinetic Monte Carlo (rejection-free, Gillespie / BKL) on a RateNetwork: an independent check of the solves.

Each trajectory starts in a minimum of A drawn by harmonic population, waits an exponential time of mean
1 / k_i in state i, hops to j with probability k_ij / k_i, and stops on entering B; its first-passage time
is the sum of its waits. The mean over N trajectories estimates the MFPT, with standard error
std / sqrt(N) (Bortz, Kalos & Lebowitz, J. Comput. Phys. 17, 10 (1975); Gillespie, J. Comput. Phys. 22,
403 (1976)). Compiled with numba, seeded: one seed gives the same trajectories on every machine.

Bounded: the trajectories together make at most ``max_hops`` hops; :func:`expected_hops` (from the linear
solve) says beforehand what N trajectories will take, and a budget that runs out anyway is reported
(``completed`` < N), never hidden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..errors import HydraInputError
from .network import RateNetwork
from .solve import jump_chain

MAX_HOPS = 200_000_000  # ~6 s on one core (31 ns per hop, measured on the paper24 network of tests/kinetics)


@dataclass(frozen=True)
class KMCResult:
    n: int  # trajectories asked for
    completed: int  # trajectories that reached B within the hop budget
    mfpt: float
    stderr: float
    mean_hops: float
    seed: int

    def to_dict(self) -> dict:
        return {"n": self.n, "completed": self.completed, "mfpt": self.mfpt, "stderr": self.stderr,
                "mean_hops": self.mean_hops, "seed": self.seed}


@numba.njit(cache=True)
def _trajectories(indptr, indices, cumulative, dwell, absorbing, starts, seed, max_hops):
    """First-passage times (scaled units) and hop counts of one trajectory per start; -1 where the hop budget
    ran out. ``cumulative``: per row, the running sum of the jump probabilities (last entry 1)."""
    np.random.seed(seed)
    n_traj = starts.shape[0]
    times = np.full(n_traj, -1.0)
    hops = np.zeros(n_traj, dtype=np.int64)
    budget = max_hops
    for t in range(n_traj):
        state = starts[t]
        elapsed = 0.0
        count = 0
        while not absorbing[state] and budget > 0:
            elapsed += dwell[state] * -math.log(1.0 - np.random.random())
            u = np.random.random()
            lo = indptr[state]
            hi = indptr[state + 1] - 1
            while lo < hi:  # first entry with cumulative > u (binary search)
                mid = (lo + hi) // 2
                if cumulative[mid] > u:
                    hi = mid
                else:
                    lo = mid + 1
            state = indices[lo]
            count += 1
            budget -= 1
        hops[t] = count
        if absorbing[state]:
            times[t] = elapsed
    return times, hops


def check_kmc(n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise HydraInputError(f"--kmc must be an integer >= 1 (number of trajectories), got {n!r}")
    return int(n)


def run_kmc(net: RateNetwork, n: int, seed: int, expected_hops_from_a: float | None = None,
            max_hops: int = MAX_HOPS) -> KMCResult:
    """N trajectories from A (module docstring). ``expected_hops_from_a``: the solve's mean number of hops
    from A; when N of them exceed ``max_hops`` the request is refused before any trajectory runs."""
    n = check_kmc(n)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise HydraInputError(f"--seed must be an integer >= 0, got {seed!r}")
    if expected_hops_from_a is not None and n * expected_hops_from_a > max_hops:
        raise HydraInputError(
            f"--kmc {n}: a trajectory from A makes {expected_hops_from_a:.3g} hops on average (linear solve), so "
            f"{n} of them would take ~{n * expected_hops_from_a:.3g} hops, beyond the budget of {max_hops:.0e}; "
            "ask for fewer trajectories or a higher temperature")
    P, dwell = jump_chain(net)
    P = P.tocsr()
    P.sort_indices()
    cumulative = np.empty_like(P.data)
    for row in range(net.n):  # running sums per row (a loop over rows; sizes are bounded by the network)
        lo, hi = P.indptr[row], P.indptr[row + 1]
        c = np.cumsum(P.data[lo:hi])
        cumulative[lo:hi] = c / c[-1] if hi > lo else c
    absorbing = np.zeros(net.n, dtype=np.bool_)
    absorbing[net.sink] = True
    rng = np.random.default_rng(seed)
    starts = rng.choice(net.source, size=n, p=net.source_weights()).astype(np.int64)
    times, hops = _trajectories(P.indptr.astype(np.int64), P.indices.astype(np.int64), cumulative, dwell,
                                absorbing, starts, int(rng.integers(0, 2**31 - 1)), int(max_hops))
    ok = times >= 0.0
    completed = int(np.count_nonzero(ok))
    scale = math.exp(-net.ln_rate_scale)
    if completed == 0:
        return KMCResult(n, 0, math.nan, math.nan, float(hops.mean()), int(seed))
    t = times[ok] * scale
    stderr = float(np.std(t, ddof=1) / math.sqrt(completed)) if completed > 1 else math.nan
    return KMCResult(n, completed, float(t.mean()), stderr, float(hops[ok].mean()), int(seed))
