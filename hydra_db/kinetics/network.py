"""The rate network of a stored exploration: records in, a sparse rate matrix out, every request checked.

This module never touches the database: ``hydra_db.store.harmonic.read_network`` (or a test) hands it
:class:`MinimumData` and :class:`SaddleData` records. A saddle joins two distinct minima when both of its
edges are stored; a saddle with one minimum (its descent pending or failed) or with the same minimum on
both sides carries no rate between distinct minima and is left out. Several saddles between one pair of
minima add their rates.

:func:`build_network` checks the request before anything is computed (every problem is a HydraInputError,
the CLI's exit status 2): the temperature, the two sets of minima, that B is reachable from every minimum of
A, and that every state of that connected part has harmonic data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from ..errors import HydraInputError
from .rates import MODELS, ln_population, ln_rate

class NotInNetwork(HydraInputError):
    """Minima that are not minima of the run, or a target not reachable from the start (HTTP: 404)."""


class NetworkConflict(HydraInputError):
    """A request the stored network cannot answer as it stands: overlapping sets, states without harmonic data,
    rates beyond double precision (HTTP: 409)."""


HARMONIC_FILL_COMMAND = "hydra-db db harmonic --db URL --run {run}"
SHOWN_IDS = 12  # ids listed in an error message, at most
# Largest ln(k_max / k_min) the linear solves are asked to handle: 700 keeps every scaled rate a normal double
# (>= e^-708); the solves lose accuracy well before that (README, kinetics).
MAX_LN_RATE_SPAN = 700.0


@dataclass(frozen=True)
class MinimumData:
    id: int
    energy: float
    ln_prod_eig: float | None
    n_zero: int | None


@dataclass(frozen=True)
class SaddleData:
    id: int
    energy: float
    ln_prod_eig: float | None
    unstable_eig: float | None
    n_zero: int | None
    minima: tuple[int, ...]  # the minima of its stored edges


@dataclass
class RateNetwork:
    """The connected part of the network that holds A and B, at one temperature and model.

    ``ids[i]``: database id of state i; ``ln_pop``: normalised ln harmonic populations; ``rate``: CSR matrix,
    ``rate[i, j]`` = k_ij summed over the saddles joining i and j; ``crossings``: per saddle used
    ``(saddle id, i, j, ln k_ij, ln k_ji)`` (unscaled); ``source``/``sink``: indices of A and B; ``dimension_mismatch``:
    saddles whose number of zero modes differs from one of their minima's (rates.py)."""

    temperature: float
    model: str
    ids: np.ndarray
    energies: np.ndarray
    ln_pop: np.ndarray
    rate: sparse.csr_matrix
    crossings: list[tuple[int, int, int, float, float]]
    source: np.ndarray
    sink: np.ndarray
    dimension_mismatch: list[int] = field(default_factory=list)
    n_minima_total: int = 0
    # ``rate`` holds k / exp(ln_rate_scale) (the fastest crossing is 1), so that no rate underflows; times
    # computed from it are in units of exp(-ln_rate_scale)
    ln_rate_scale: float = 0.0

    @property
    def n(self) -> int:
        return int(self.ids.size)

    def source_weights(self) -> np.ndarray:
        """The harmonic populations of the minima of A, normalised over A (a start in A)."""
        w = np.exp(self.ln_pop[self.source] - np.max(self.ln_pop[self.source]))
        return w / w.sum()

    def source_mean(self, values: np.ndarray) -> float:
        """Population-weighted mean over A of a per-state quantity."""
        return float(np.sum(self.source_weights() * np.asarray(values)[self.source]))

    @property
    def escape(self) -> np.ndarray:
        return np.asarray(self.rate.sum(axis=1)).ravel()


def _shown(ids: Sequence[int]) -> str:
    ids = sorted(ids)
    text = ", ".join(map(str, ids[:SHOWN_IDS]))
    return text + (f", ... ({len(ids)} in all)" if len(ids) > SHOWN_IDS else "")


def check_temperature(temperature) -> float:
    try:
        t = float(temperature)
    except (TypeError, ValueError):
        raise HydraInputError(f"--temperature must be a finite number > 0, got {temperature!r}") from None
    if not (math.isfinite(t) and t > 0.0):
        raise HydraInputError(f"--temperature must be a finite number > 0 (in units of epsilon, k_B = 1), got {temperature!r}")
    return t


def check_model(model: str) -> str:
    if model not in MODELS:
        raise HydraInputError(f"--model must be one of {', '.join(MODELS)}, got {model!r}")
    return model


def parse_ids(text, flag: str) -> list[int]:
    """``"3,5,8"`` (or a list of ints) -> [3, 5, 8]; an empty or non-integer list is an error naming ``flag``."""
    items = text if isinstance(text, (list, tuple)) else [p.strip() for p in str(text).split(",") if p.strip()]
    if not items:
        raise HydraInputError(f"{flag} needs at least one minimum id (integers, comma-separated), got {text!r}")
    out = []
    for item in items:
        try:
            value = int(item)
        except (TypeError, ValueError):
            raise HydraInputError(f"{flag}: minimum ids are integers (the number in the export's node id m<ID>), "
                                  f"got {item!r}") from None
        if isinstance(item, float) and item != value or isinstance(item, bool):
            raise HydraInputError(f"{flag}: minimum ids are integers, got {item!r}")
        out.append(value)
    return sorted(set(out))


def check_sets(source: Sequence[int], sink: Sequence[int], minima_ids: set[int]) -> None:
    if not source:
        raise HydraInputError("--from needs at least one minimum id")
    if not sink:
        raise HydraInputError("--to needs at least one minimum id")
    both = set(source) & set(sink)
    if both:
        raise NetworkConflict(f"--from and --to overlap in minima {_shown(both)}: a state cannot be start and target")
    for flag, ids in (("--from", source), ("--to", sink)):
        unknown = [i for i in ids if i not in minima_ids]
        if unknown:
            raise NotInNetwork(f"{flag}: {_shown(unknown)} {'is not a minimum' if len(unknown) == 1 else 'are not minima'} "
                                  f"of this run ({len(minima_ids)} minima stored)")


def missing_harmonic_error(minima_ids: Sequence[int], saddle_ids: Sequence[int], run_id: int | None,
                           with_unstable: bool = False) -> HydraInputError:
    """The error for states without harmonic data: which ones, why, and the command that fills them in."""
    what = "; ".join(p for p in (f"minima {_shown(minima_ids)}" if minima_ids else "",
                                 f"saddles {_shown(saddle_ids)}" if saddle_ids else "") if p)
    return NetworkConflict(
        f"states without harmonic data (ln_prod_eig{', unstable_eig' if with_unstable else ''}): {what}. They were "
        "stored before the harmonic data were kept, or their zero modes were not the expected ones; fill them in "
        f"with `{HARMONIC_FILL_COMMAND.format(run=run_id if run_id is not None else 'ID')}`")


def joining_saddles(saddles: Sequence[SaddleData], minima_ids: set[int]) -> list[SaddleData]:
    """The saddles whose stored edges join two distinct stored minima."""
    out = []
    for s in saddles:
        ends = sorted({m for m in s.minima if m in minima_ids})
        if len(ends) == 2:
            out.append(s)
    return out


def build_network(minima: Sequence[MinimumData], saddles: Sequence[SaddleData], temperature, source, sink,
                  model: str = "htst", run_id: int | None = None) -> RateNetwork:
    """Check the request (module docstring) and build the rate matrix of the part of the network that holds
    ``source`` (A) and ``sink`` (B)."""
    temperature = check_temperature(temperature)
    model = check_model(model)
    by_id = {m.id: m for m in minima}
    source, sink = sorted(set(source)), sorted(set(sink))
    check_sets(source, sink, set(by_id))
    links = joining_saddles(saddles, set(by_id))
    index = {mid: i for i, mid in enumerate(sorted(by_id))}
    n_all = len(index)
    a = np.array([index[min(s.minima)] for s in links] if links else [], dtype=np.int64)
    b = np.array([index[max(s.minima)] for s in links] if links else [], dtype=np.int64)
    adjacency = sparse.coo_matrix((np.ones(a.size), (a, b)), shape=(n_all, n_all))
    _, label = connected_components(adjacency, directed=False)
    ids_sorted = np.array(sorted(by_id), dtype=np.int64)
    sink_labels = {int(label[index[j]]) for j in sink}
    part = None
    for i in source:
        if int(label[index[i]]) not in sink_labels:
            members = ids_sorted[label == label[index[i]]].tolist()
            raise NotInNetwork(
                f"--to: no minimum of {_shown(sink)} is reachable from minimum {i}: it lies in a part of the stored "
                f"network of {len(members)} minim{'um' if len(members) == 1 else 'a'} ({_shown(members)}) that no "
                "stored saddle joins to the rest; explore further (hydra-db explore) or choose minima of one part")
        part = int(label[index[i]]) if part is None else part
        if int(label[index[i]]) != part:
            raise NotInNetwork(f"--from: minima {_shown(source)} lie in different parts of the network; give minima "
                                  "of one connected part")
    outside = [j for j in sink if int(label[index[j]]) != part]
    if outside:
        raise NotInNetwork(f"--to: minima {_shown(outside)} are not reachable from --from {_shown(source)} (no chain "
                              "of stored saddles joins them); leave them out or explore further")
    keep_ids = ids_sorted[label == part]
    used = [s for s in links if int(label[index[s.minima[0]]]) == part]
    missing_m = [int(m) for m in keep_ids if by_id[int(m)].ln_prod_eig is None]
    missing_s = [s.id for s in used if s.ln_prod_eig is None or (model == "overdamped" and s.unstable_eig is None)]
    if missing_m or missing_s:
        raise missing_harmonic_error(missing_m, missing_s, run_id, with_unstable=model == "overdamped")
    local = {int(m): k for k, m in enumerate(keep_ids)}
    energies = np.array([by_id[int(m)].energy for m in keep_ids])
    ln_pop = np.array([ln_population(by_id[int(m)].energy, by_id[int(m)].ln_prod_eig, temperature) for m in keep_ids])
    ln_pop -= _logsumexp(ln_pop)
    rows, cols, vals, crossings, mismatch = [], [], [], [], []  # vals: ln k
    for s in used:
        i, j = (local[m] for m in sorted(set(s.minima)))
        mi, mj = by_id[int(keep_ids[i])], by_id[int(keep_ids[j])]
        ln_ij = ln_rate(model, mi.energy, mi.ln_prod_eig, s.energy, s.ln_prod_eig, s.unstable_eig, temperature)
        ln_ji = ln_rate(model, mj.energy, mj.ln_prod_eig, s.energy, s.ln_prod_eig, s.unstable_eig, temperature)
        crossings.append((s.id, i, j, ln_ij, ln_ji))
        rows += [i, j]
        cols += [j, i]
        vals += [ln_ij, ln_ji]
        if s.n_zero is not None and any(m.n_zero is not None and m.n_zero != s.n_zero for m in (mi, mj)):
            mismatch.append(s.id)
    n = keep_ids.size
    ln_k = np.array(vals, dtype=np.float64)
    ln_scale = float(ln_k.max())
    if ln_scale - float(ln_k.min()) > MAX_LN_RATE_SPAN:
        raise NetworkConflict(
            f"--temperature {temperature:g} is too low for this network: its rates span a factor e^"
            f"{ln_scale - float(ln_k.min()):.0f}, beyond double precision (e^{MAX_LN_RATE_SPAN:.0f}); raise the "
            "temperature or choose minima of a smaller part")
    rate = sparse.csr_matrix((np.exp(ln_k - ln_scale), (np.array(rows, dtype=np.int64),
                              np.array(cols, dtype=np.int64))), shape=(n, n))  # duplicates (parallel saddles) add
    return RateNetwork(temperature=temperature, model=model, ids=keep_ids, energies=energies, ln_pop=ln_pop, rate=rate,
                       crossings=crossings, source=np.array([local[i] for i in source], dtype=np.int64),
                       sink=np.array([local[j] for j in sink], dtype=np.int64), dimension_mismatch=sorted(mismatch),
                       n_minima_total=n_all, ln_rate_scale=ln_scale)


def _logsumexp(x: np.ndarray) -> float:
    top = float(np.max(x))
    return top + math.log(float(np.sum(np.exp(x - top))))
