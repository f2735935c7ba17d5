"""Fresh samples for the experiments when no stored run has them: a short exploration, and K strings per minimum.

- :func:`explore_minima`: the stored exploration (``hydra-db explore``'s loop, one in-process worker, a
  temporary database) of ``n_minima`` minima from the system's start (the paper's "short run with
  conservative parameters").
- :func:`climb_from_minima`: ``k`` climbing strings from each minimum (engine ``climb``), returning every
  string's raw outcome: the saddle coordinates of *every* converged string, degenerate copies included, which
  is what the pairwise-distance experiment needs, and per-minimum attempt lists for the saddle-count
  experiment (saddles grouped within ``tol_sad``).

Seeds: the climb of string i of minimum j uses ``SeedSequence([seed, j, i])``, so the result does not depend
on the number of processes or the order in which tasks finish.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import HydraInputError
from ..params import HSMParams
from .basin import resolve_processes, run_pool
from ..identity import identity_distance
from ..progress import progress_bar
from .saddle_counts import MinimumAttempts


def _distance(potential, a, b) -> float:
    return identity_distance(potential, a, b)


def climb_seed(seed: int, minimum_index: int, string_index: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(minimum_index), int(string_index)])
               .generate_state(1, dtype=np.uint32)[0])


@dataclass
class RawClimb:
    """What the experiments keep of one climbing string (small enough to send between processes)."""

    status: str
    success: bool
    saddle: np.ndarray | None
    energy: float | None
    steps: int
    wall_s: float


def _climb_chunk(args):
    from ..engine import climb

    potential, x_min, params_dict, seeds = args
    params = HSMParams.from_dict(params_dict)
    out = []
    for s in seeds:
        c = climb(potential, x_min, params, int(s))
        out.append(RawClimb(c.status, bool(c.success), potential.wrap(c.saddle) if c.success else None,
                            float(c.energy) if c.success else None, int(c.steps), float(c.wall_s)))
    return out


def group_states(potential, states: list[np.ndarray], tol: float) -> list[int]:
    """Greedy grouping in order (first state of a group is its representative): label per state."""
    reps: list[np.ndarray] = []
    labels = []
    for x in states:
        for j, r in enumerate(reps):
            if _distance(potential, x, r) <= tol:
                labels.append(j)
                break
        else:
            labels.append(len(reps))
            reps.append(x)
    return labels


@dataclass
class ClimbSample:
    """k strings from each of several minima."""

    minimum_ids: list
    minimum_energies: list[float]
    climbs: list[list[RawClimb]]  # [minimum][string]
    attempts: list[MinimumAttempts] = field(default_factory=list)

    def raw_saddles(self) -> list[np.ndarray]:
        """Every converged string's saddle, degenerate copies included."""
        return [c.saddle for row in self.climbs for c in row if c.success]


def climb_from_minima(potential, minima: list[np.ndarray], k: int, params: HSMParams, seed: int,
                      processes: int | None = 1, minimum_ids: list | None = None, chunk: int = 10,
                      progress: bool = False) -> ClimbSample:
    """``k`` climbs from every minimum (parallel over processes), grouped into distinct saddles per minimum."""
    if int(k) < 1:
        raise HydraInputError(f"the number of strings per minimum must be >= 1, got {k!r}")
    ids = list(range(len(minima))) if minimum_ids is None else list(minimum_ids)
    pd = params.to_dict()
    tasks, owners = [], []
    for j, x in enumerate(minima):
        seeds = [climb_seed(seed, j, i) for i in range(int(k))]
        for start in range(0, len(seeds), chunk):
            tasks.append((potential, np.asarray(x, dtype=np.float64), pd, seeds[start:start + chunk]))
            owners.append(j)
    nproc = resolve_processes(processes, len(tasks))
    with progress_bar(len(tasks), f"climbing {k} strings x {len(minima)} minima (chunks)", enabled=progress) as bar:
        if nproc == 1:
            results = []
            for t in tasks:
                results.append(_climb_chunk(t))
                bar.update()
        else:
            results = run_pool(_climb_chunk, tasks, nproc, bar)
    climbs: list[list[RawClimb]] = [[] for _ in minima]
    for j, r in zip(owners, results):
        climbs[j].extend(r)
    energies = [float(potential.energy(np.asarray(x, dtype=np.float64))) for x in minima]
    sample = ClimbSample(ids, energies, climbs)
    for j, row in enumerate(climbs):
        ok = [c for c in row if c.success]
        labels = iter(group_states(potential, [c.saddle for c in ok], params.tol_sad))
        keys = [next(labels) if c.success else None for c in row]
        energy_of: dict = {}
        for c, key in zip(row, keys):
            if key is not None:
                energy_of.setdefault(key, c.energy)
        sample.attempts.append(MinimumAttempts(ids[j], energies[j], keys, energy_of))
    return sample


@dataclass
class Exploration:
    minima: list[np.ndarray]
    energies: list[float]
    saddles: list[np.ndarray]  # distinct saddles of the exploration
    saddle_energies: list[float]
    edges: list[tuple[int, int]]  # (minimum index, saddle index)
    n_steps: int  # minima explored (each: n_strings climbs and the descents of its new saddles)


def explore_minima(system, params: HSMParams, n_minima: int, seed: int, progress: bool = False) -> Exploration:
    """A short exploration of ``n_minima`` minima, breadth first from the system's start: the stored Hydra loop
    (``explore.prepare_run`` and one in-process queue worker, what ``hydra-db explore`` runs, with the store's
    indexed dedup) into a temporary SQLite database, read back through the store's graph reader. Minima come
    in discovery order, the start's descent first."""
    import tempfile

    from ..explore import prepare_run
    from ..store.db import open_db
    from ..worker import run_worker
    from .dbread import load_run

    if isinstance(n_minima, bool) or not isinstance(n_minima, (int, np.integer)) or int(n_minima) < 1:
        raise HydraInputError(f"n_minima must be an integer >= 1, got {n_minima!r}")
    with tempfile.TemporaryDirectory(prefix="hydra-sample-") as tmp:
        url = f"sqlite:///{tmp}/sample.db"
        db = open_db(url, create=True)
        try:
            run_id = prepare_run(db, system, params, seed=int(seed), order="bfs", max_minima=int(n_minima))
        finally:
            db.dispose()
        with progress_bar(1, f"exploring {int(n_minima)} minima", enabled=progress) as bar:
            summary = run_worker(url, run_id, poll_s=0.01)
            bar.update()
        if summary.stopped_by == "signal":  # (Ctrl-C / SIGTERM: the worker released its task)
            raise KeyboardInterrupt
        run = load_run(url, run_id)
    index_of_minimum = {m.id: i for i, m in enumerate(run.minima)}
    index_of_saddle = {s.id: i for i, s in enumerate(run.saddles)}
    return Exploration([m.coords for m in run.minima], [m.energy for m in run.minima],
                       [s.coords for s in run.saddles], [s.energy for s in run.saddles],
                       [(index_of_minimum[m], index_of_saddle[s]) for m, s in run.edges], len(run.attempts))
