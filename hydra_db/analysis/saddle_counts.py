"""Experiment 3 of the paper (Sec. 4.3, Figs. 6-8): how many strings find how many distinct saddles.

Each explored minimum has an ordered list of string attempts; an attempt is the key of the distinct saddle
it reached (any hashable: a saddle id, a cluster label) or None when the string failed. For the first K
strings of each minimum:

- ``n_unique(K)``: distinct saddles among them (the histograms of Fig. 6);
- efficiency ``n_unique(K) / K``: the fraction of strings that found a saddle not found before (Fig. 7);
- mean barrier ``mean(E_s - E_min)`` over the distinct saddles found (Fig. 8).

Next to the sequential count (the paper's definition: first string, then a second, a third...) we report
its expectation over random orderings of the same attempts (rarefaction, Hurlbert 1971):
E[n_unique(K)] = sum_s [1 - C(N - n_s, K) / C(N, K)] with n_s the number of the N strings that reached s.
It estimates the same quantity with less noise: one early repeat in the sequential count can move the
crossing below by several strings when there are few minima.

The suggested ``n_strings`` is the K at which that expected efficiency, averaged over minima, falls to 50%,
half of its ideal maximum 1 (every string finds a new saddle): the paper's "choosing an efficiency of 50%
(half the maximum) would dictate n_s = 20". Beside it we report the sequential crossing, and the crossing
of half the *observed* maximum (which is below 1 when some strings fail, so that crossing comes later). The mean barrier "levels off" (Fig. 8) at the smallest K after
which it stays within 10% of its value at the largest K.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaln

from ..errors import HydraInputError
from .knee import check_grid

# Fewest minima for a saddle-count analysis (a histogram over minima of one bar is not a distribution).
MIN_MINIMA_SADDLES = 2


@dataclass
class MinimumAttempts:
    """Ordered string outcomes of one minimum: ``keys[i]`` is the distinct saddle string i reached, or None."""

    minimum: Hashable
    energy: float
    keys: list
    saddle_energies: dict = field(default_factory=dict)  # key -> saddle energy

    def __post_init__(self) -> None:
        missing = [k for k in self.keys if k is not None and k not in self.saddle_energies]
        if missing:
            raise HydraInputError(f"minimum {self.minimum!r}: saddle(s) {missing[:3]} have no energy")


def unique_counts(keys: Sequence) -> np.ndarray:
    """``out[K-1]`` = number of distinct non-None keys among ``keys[:K]``, for K = 1..len(keys)."""
    seen: set = set()
    out = np.empty(len(keys), dtype=np.int64)
    for i, k in enumerate(keys):
        if k is not None:
            seen.add(k)
        out[i] = len(seen)
    return out


def expected_unique_counts(keys: Sequence) -> np.ndarray:
    """``out[K-1]`` = E[distinct saddles among K strings drawn without replacement], K = 1..N (rarefaction)."""
    n = len(keys)
    counts = {}
    for k in keys:
        if k is not None:
            counts[k] = counts.get(k, 0) + 1
    K = np.arange(1, n + 1)

    def log_comb(a, b):  # log C(a, b), -inf where b > a
        a = np.asarray(a, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            val = gammaln(a + 1) - gammaln(b + 1) - gammaln(a - b + 1)
        return np.where(b <= a, val, -np.inf)

    total = np.zeros(n)
    denom = log_comb(np.full(n, n), K)
    for c in counts.values():
        total += 1.0 - np.exp(log_comb(np.full(n, n - c), K) - denom)
    return total


def barrier_curve(attempts: MinimumAttempts) -> np.ndarray:
    """``out[K-1]``: mean barrier E_s - E_min over the distinct saddles among the first K strings (NaN if none)."""
    seen: dict = {}
    out = np.empty(len(attempts.keys))
    for i, k in enumerate(attempts.keys):
        if k is not None and k not in seen:
            seen[k] = attempts.saddle_energies[k] - attempts.energy
        out[i] = np.mean(list(seen.values())) if seen else np.nan
    return out


def suggest_n_strings(K: np.ndarray, efficiency: np.ndarray, level: float | None = 0.5) -> tuple[float | None, str]:
    """Smallest K (linearly interpolated) after the curve's maximum where ``efficiency`` falls to ``level``
    (None: half the curve's maximum)."""
    K = np.asarray(K, dtype=np.float64)
    eff = np.asarray(efficiency, dtype=np.float64)
    ok = np.isfinite(eff)
    K, eff = K[ok], eff[ok]
    if eff.size == 0 or eff.max() <= 0:
        return None, "no string found a saddle, so the efficiency is zero everywhere"
    half = 0.5 * eff.max() if level is None else float(level)
    what = "half its maximum" if level is None else f"{half:.0%}"
    i_max = int(np.argmax(eff))
    below = np.flatnonzero(eff[i_max:] <= half)
    if below.size == 0:
        return None, (f"the efficiency stays above {what} ({half:.2f}) up to K={K[-1]:.0f}; "
                      "send more strings per minimum")
    j = i_max + int(below[0])
    if j == i_max:
        return float(K[j]), f"the efficiency is at most {what} ({half:.2f}) from K={K[j]:.0f}"
    k0, k1, e0, e1 = K[j - 1], K[j], eff[j - 1], eff[j]
    k_half = k0 + (e0 - half) / (e0 - e1) * (k1 - k0) if e0 != e1 else k1
    return float(k_half), f"efficiency falls to {what} ({half:.2f}) at K={k_half:.1f}"


def plateau_strings(K: np.ndarray, curve: np.ndarray, rel_tol: float = 0.1) -> float | None:
    """Smallest K after which ``curve`` stays within ``rel_tol`` of its final value (where Fig. 8 levels off)."""
    c = np.asarray(curve, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    ok = np.isfinite(c)
    if not ok.any():
        return None
    c, K = c[ok], K[ok]
    final = c[-1]
    outside = np.flatnonzero(np.abs(c - final) > rel_tol * abs(final))
    return float(K[0]) if outside.size == 0 else float(K[min(outside[-1] + 1, K.size - 1)])


@dataclass
class SaddleCountAnalysis:
    grid: np.ndarray  # the K values of the histograms
    minima: list
    n_unique: np.ndarray  # (n_minima, len(grid)) distinct saddles in the first K strings
    K_all: np.ndarray  # 1..K_max
    efficiency: np.ndarray  # (K_max,) mean over minima of n_unique(K)/K
    efficiency_expected: np.ndarray  # (K_max,) same with the rarefaction expectation
    barrier: np.ndarray  # (n_minima, K_max) mean barrier of the distinct saddles found in the first K
    mean_barrier: np.ndarray  # (K_max,) nanmean over minima
    suggested_n_strings: float | None  # 50% crossing of efficiency_expected
    message: str
    barrier_plateau: float | None
    success_fraction: float  # fraction of all strings that reached a saddle
    sequential_n_strings: float | None = None  # 50% crossing of the sequential efficiency
    half_observed_n_strings: float | None = None  # crossing of half the observed maximum of efficiency_expected

    def suggested(self) -> dict:
        return {} if self.suggested_n_strings is None else {"n_strings": int(np.ceil(self.suggested_n_strings))}

    def to_dict(self) -> dict:
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, dtype=float).ravel()]

        return {
            "grid": self.grid.astype(int).tolist(),
            "minima": [m if isinstance(m, (int, str)) else repr(m) for m in self.minima],
            "n_unique": self.n_unique.tolist(),
            "K": self.K_all.astype(int).tolist(),
            "efficiency": clean(self.efficiency),
            "efficiency_expected": clean(self.efficiency_expected),
            "barrier": [clean(row) for row in self.barrier],
            "mean_barrier": clean(self.mean_barrier),
            "success_fraction": self.success_fraction,
            "n_strings_half_efficiency": self.suggested_n_strings,
            "n_strings_half_efficiency_sequential": self.sequential_n_strings,
            "n_strings_half_observed_maximum": self.half_observed_n_strings,
            "barrier_plateau_strings": self.barrier_plateau,
            "message": self.message,
            "suggested": self.suggested(),
        }


def analyze_saddle_counts(attempts: Sequence[MinimumAttempts], grid: Sequence[int] = (20, 40, 60, 80, 100),
                          ) -> SaddleCountAnalysis:
    """Figs. 6-8 from per-minimum string outcomes. Every minimum needs at least max(grid) attempts."""
    g = check_grid(grid, "string-count grid (--grid)")
    if np.any(g != np.round(g)):
        raise HydraInputError(f"string-count grid must hold integers, got {g.tolist()}")
    g = g.astype(np.int64)
    k_max = int(g[-1])
    usable = [a for a in attempts if len(a.keys) >= k_max]
    if len(usable) < MIN_MINIMA_SADDLES:
        raise HydraInputError(
            f"the saddle-count analysis needs at least {MIN_MINIMA_SADDLES} minima with {k_max} string attempts "
            f"each (the largest grid value); {len(usable)} of {len(attempts)} minima have that many")
    uniq = np.array([unique_counts(a.keys[:k_max]) for a in usable])  # (n, k_max)
    expd = np.array([expected_unique_counts(a.keys[:k_max]) for a in usable])
    K = np.arange(1, k_max + 1)
    efficiency = (uniq / K).mean(axis=0)
    efficiency_expected = (expd / K).mean(axis=0)
    barrier = np.array([barrier_curve(MinimumAttempts(a.minimum, a.energy, a.keys[:k_max], a.saddle_energies))
                        for a in usable])
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean_barrier = np.nanmean(barrier, axis=0)
    suggestion, message = suggest_n_strings(K, efficiency_expected)
    sequential, _ = suggest_n_strings(K, efficiency)
    half_observed, _ = suggest_n_strings(K, efficiency_expected, level=None)
    n_success = sum(k is not None for a in usable for k in a.keys[:k_max])
    return SaddleCountAnalysis(
        grid=g, minima=[a.minimum for a in usable], n_unique=uniq[:, g - 1], K_all=K, efficiency=efficiency,
        efficiency_expected=efficiency_expected, barrier=barrier, mean_barrier=mean_barrier,
        suggested_n_strings=suggestion, message=message, barrier_plateau=plateau_strings(K, mean_barrier),
        success_fraction=n_success / (k_max * len(usable)), sequential_n_strings=sequential,
        half_observed_n_strings=half_observed)
