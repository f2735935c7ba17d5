"""Experiment 1 of the paper (Sec. 4.1, Fig. 4): pairwise distances between critical points, and tol.

A set of possibly degenerate minima (or saddles) gives two populations of pairwise distances: the large ones
between clearly distinct states, and the small ones between copies of one state found from different
directions. The uniqueness tolerance ``tol`` belongs in the gap between them.

Gap rule (documented in docs/paper-reproduction.md): sort the log10 distances and take the widest interval
that holds none of them (or, with ``noise_fraction > 0``, at most ``floor(noise_fraction * n)`` of them, so a
few stray pairs do not split the gap) with more than that many distances on each side. A gap narrower than
``min_gap_decades`` is not a gap. The default allows no stray pairs: pair counts are weighted by how often
each state was found (two saddles reached by 10 strings each give 100 pairs), so a "noise" allowance in pairs
can swallow a real pair of close, distinct saddles. The suggested tolerance is half a decade below the upper edge of the gap (the closest clearly
distinct pair), or the gap's geometric middle if the gap is narrower than one decade:

    log10 tol = upper - min(0.5, (upper - lower) / 2)

On the paper's histogram (gap 10^-2.5 .. 10^-1.5) this gives 10^-2, the paper's choice. Staying close to the
distinct population, rather than at the middle of a gap many decades wide, lets tol absorb copies that are
less converged than the ones in the sample while keeping a factor ~3 margin to the closest distinct pair.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from tqdm import tqdm

from ..errors import HydraInputError

# Distances of exactly zero (bitwise copies) are shown at this floor on the log axis.
LOG_FLOOR = 1e-16
# A tol needs at least this many points of one kind: 4 points give 6 pairwise distances.
MIN_POINTS_PAIRWISE = 4
# Above this many pairs the JSON keeps the histogram (the data behind the figure) but not every distance.
MAX_RAW_PAIRS_JSON = 20_000


def condensed(n: int, pair: Callable[[int, int], float], progress: tqdm | None = None) -> np.ndarray:
    """``pair(i, j)`` for i < j in scipy ``pdist`` order: (0,1), (0,2), ..., (1,2), ..."""
    out = np.empty(n * (n - 1) // 2)
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            out[k] = pair(i, j)
            k += 1
        if progress is not None:
            progress.update()
    return out


def pairwise_distances(points: Sequence[np.ndarray] | np.ndarray, distance: Callable[[np.ndarray, np.ndarray], float],
                       progress: tqdm | None = None) -> np.ndarray:
    """Condensed pairwise distances (scipy ``pdist`` order) under ``distance(a, b)``."""
    pts = [np.asarray(p, dtype=np.float64) for p in points]
    return condensed(len(pts), lambda i, j: distance(pts[i], pts[j]), progress)


def state_pairwise_distances(potential, points, progress: tqdm | None = None) -> np.ndarray:
    """Pairwise :func:`hydra_db.identity.identity_distance` (per-particle minimum image, rattlers of either
    state excluded), condensed order, one batched row at a time (``identity.state_distances``)."""
    from ..identity import state_distances

    X = np.array([np.asarray(p, dtype=np.float64) for p in points]).reshape(len(points), potential.ndof)
    n = X.shape[0]
    masks = np.array([np.asarray(potential.rattler_mask(x), dtype=bool) for x in X]).reshape(n, potential.n_particles)
    out = np.empty(n * (n - 1) // 2)
    k = 0
    for i in range(n - 1):
        out[k:k + n - 1 - i] = state_distances(potential, X[i], X[i + 1:], masks[i], masks[i + 1:])
        k += n - 1 - i
        if progress is not None:
            progress.update()
    if progress is not None and n:
        progress.update()
    return out


def log10_distances(distances: np.ndarray) -> np.ndarray:
    d = np.asarray(distances, dtype=np.float64).ravel()
    if d.size and (not np.all(np.isfinite(d)) or np.any(d < 0)):
        raise HydraInputError("distances must be finite and >= 0")
    return np.log10(np.maximum(d, LOG_FLOOR))


@dataclass(frozen=True)
class Gap:
    """An interval of log10 distance with at most ``n_inside`` distances in it."""

    lower: float  # log10 of the largest distance of the degenerate (lower) population
    upper: float  # log10 of the smallest distance of the distinct (upper) population
    n_below: int
    n_inside: int
    n_above: int

    @property
    def width(self) -> float:
        return self.upper - self.lower


def find_gap(distances: np.ndarray, noise_fraction: float = 0.0, min_gap_decades: float = 0.5) -> Gap | None:
    """The widest low-density interval of log10 distance between two populations, or None.

    ``noise_fraction`` of the distances may lie inside the gap; each side must hold more than that many.
    """
    if not 0.0 <= noise_fraction < 0.5:
        raise HydraInputError(f"noise_fraction must be in [0, 0.5), got {noise_fraction!r}")
    if not min_gap_decades > 0:
        raise HydraInputError(f"min_gap_decades must be > 0, got {min_gap_decades!r}")
    v = np.sort(log10_distances(distances))
    n = v.size
    noise = int(math.floor(noise_fraction * n))
    min_side = noise + 1
    # candidate gap (v[i], v[i + noise + 1]): i + 1 points below, n - (i + noise + 1) above
    i = np.arange(min_side - 1, n - noise - 1 - min_side + 1)
    if i.size == 0:
        return None
    widths = v[i + noise + 1] - v[i]
    best = int(i[np.argmax(widths)])
    lower, upper = float(v[best]), float(v[best + noise + 1])
    if upper - lower < min_gap_decades:
        return None
    return Gap(lower=lower, upper=upper, n_below=best + 1, n_inside=noise, n_above=n - best - noise - 1)


@dataclass(frozen=True)
class TolSuggestion:
    tol: float
    gap: Gap | None
    rule: str
    message: str

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.gap is not None:
            d["gap"]["width"] = self.gap.width
        return d


def suggest_tol(distances: np.ndarray, noise_fraction: float = 0.0, min_gap_decades: float = 0.5) -> TolSuggestion:
    """Suggested uniqueness tolerance from a sample of pairwise distances (rule in the module docstring)."""
    d = np.asarray(distances, dtype=np.float64).ravel()
    if d.size == 0:
        raise HydraInputError("suggest_tol needs at least one pairwise distance")
    gap = find_gap(d, noise_fraction, min_gap_decades)
    if gap is not None:
        log_tol = gap.upper - min(0.5, gap.width / 2.0)
        return TolSuggestion(
            tol=float(10.0**log_tol), gap=gap, rule="upper edge of the gap minus min(0.5, width/2) decades",
            message=(f"gap in log10 distance between {gap.lower:.2f} and {gap.upper:.2f} "
                     f"({gap.n_below} degenerate pairs below, {gap.n_above} distinct pairs above)"))
    # No degenerate population: every pair is distinct; anything below the closest pair keeps them apart.
    log_min = float(log10_distances(d).min())
    return TolSuggestion(
        tol=float(10.0 ** (log_min - 0.5)), gap=None, rule="half a decade below the closest pair (no gap found)",
        message=(f"no gap of at least {min_gap_decades} decades: all {d.size} pairs look like one population; "
                 f"the closest pair is at 10^{log_min:.2f}"))


def log_histogram(distances: np.ndarray, bin_width: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Histogram of log10 distances on bins of ``bin_width`` decades aligned to multiples of it."""
    if not bin_width > 0:
        raise HydraInputError(f"bin_width must be > 0, got {bin_width!r}")
    v = log10_distances(distances)
    if v.size == 0:
        return np.array([0.0, bin_width]), np.zeros(1, dtype=np.int64)
    lo = math.floor(v.min() / bin_width) * bin_width
    hi = (math.floor(v.max() / bin_width) + 1) * bin_width
    edges = np.arange(lo, hi + 0.5 * bin_width, bin_width)
    counts, edges = np.histogram(v, bins=edges)
    return edges, counts


@dataclass
class PairwiseSet:
    """Pairwise distances of one kind of critical point (minima or saddles) and the tol they suggest."""

    kind: str
    n_points: int
    distances: np.ndarray
    suggestion: TolSuggestion | None
    skipped: str | None = None
    bin_edges: np.ndarray = field(default_factory=lambda: np.zeros(0))
    counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def to_dict(self) -> dict:
        return {
            "kind": self.kind, "n_points": self.n_points, "n_pairs": int(self.distances.size),
            "skipped": self.skipped,
            "log10_distances": (log10_distances(self.distances).tolist() if self.distances.size <= MAX_RAW_PAIRS_JSON
                                else None),
            "log10_min": float(log10_distances(self.distances).min()) if self.distances.size else None,
            "histogram": {"log10_bin_edges": self.bin_edges.tolist(), "counts": self.counts.tolist()},
            "suggestion": None if self.suggestion is None else self.suggestion.to_dict(),
        }


def analyze_pairwise_set(kind: str, points, distance_fn: Callable[[list], np.ndarray], bin_width: float = 0.1,
                         noise_fraction: float = 0.0, min_gap_decades: float = 0.5) -> PairwiseSet:
    n = len(points)
    if n < MIN_POINTS_PAIRWISE:
        return PairwiseSet(kind, n, np.zeros(0), None,
                           skipped=f"{n} {kind} stored; the pairwise analysis needs at least {MIN_POINTS_PAIRWISE}")
    d = distance_fn(points)
    edges, counts = log_histogram(d, bin_width)
    return PairwiseSet(kind, n, d, suggest_tol(d, noise_fraction, min_gap_decades), None, edges, counts)


def combined_suggestion(sets: Sequence[PairwiseSet]) -> dict:
    """``{"tol_min": .., "tol_sad": .., "tol": ..}``: tol is the smaller of the two (safe for both kinds)."""
    out: dict = {}
    for s in sets:
        if s.suggestion is not None:
            out["tol_min" if s.kind == "minima" else "tol_sad"] = s.suggestion.tol
    if not out:
        raise HydraInputError(
            "too few critical points for the pairwise analysis: "
            + "; ".join(s.skipped or "" for s in sets))
    out["tol"] = min(out.values())
    return out
