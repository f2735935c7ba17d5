"""The Python API over a stored exploration: ``hydra_db.open(url)`` returns a :class:`Network`.

    import hydra_db
    with hydra_db.open("sqlite:///hydra.db") as net:
        low = net.minima(where="energy<0.4", order_by="energy", limit=5)   # records, coords as numpy arrays
        g = net.graph()                                                     # networkx, ids "m12" / "s3"

Everything is read-only and goes through the store's readers (``hydra_db.store.read`` for runs and the
graph, ``hydra_db.store.listing`` for the filtered listings), each call in its own short read transaction.
Energies are in the system's energy unit ε; coordinates are ``(n_particles, dim)`` arrays wrapped into the
primary box. docs/python-api.md has a runnable example.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import HydraInputError, HydraRuntimeError

DB_URL_ENV = "HYDRA_DB_URL"


class Records(list):
    """A list of records (:class:`RunRecord`, :class:`MinimumRecord`, :class:`SaddleRecord`) that turns into
    a pandas DataFrame, one row per record, with :meth:`to_pandas`."""

    def to_pandas(self):
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("to_pandas() needs pandas, which is not installed: pip install pandas "
                              "(or pip install 'hydra-db[pandas]')") from None
        return pd.DataFrame([dataclasses.asdict(r) for r in self])


@dataclass(frozen=True)
class RunRecord:
    """One exploration: its system, HSM parameters (a dict, as ``HSMParams.to_dict``), seed and stop rules."""

    id: int
    system_name: str
    method: str
    seed: int
    state: str
    order: str
    max_minima: int | None
    max_energy: float | None
    max_depth: int | None
    n_opened: int
    code_version: str
    created_at: str | None
    params: dict
    system_spec: dict


@dataclass(frozen=True)
class MinimumRecord:
    """A stored minimum. ``node`` is its id in :meth:`Network.graph` and ``hydra-db export`` (``"m<id>"``);
    ``coords`` is ``(n_particles, dim)`` (None when listed ``with_coords=False``); energy in ε."""

    id: int
    node: str
    run_id: int
    energy: float
    coords: np.ndarray | None
    depth: int
    n_negative: int | None
    n_zero: int | None
    n_rattlers: int
    grad_max: float | None
    found_by_saddle_id: int | None


@dataclass(frozen=True)
class SaddleRecord:
    """A stored saddle (``node`` ``"s<id>"``). ``barrier``: the lowest E_saddle - E_minimum over the minima
    it joins (None until it is linked to one)."""

    id: int
    node: str
    run_id: int
    energy: float
    coords: np.ndarray | None
    barrier: float | None
    n_negative: int | None
    n_zero: int | None
    n_rattlers: int
    grad_max: float | None
    found_from_minimum_id: int | None


@dataclass(frozen=True)
class PathRecord:
    """The minimum-energy path through one saddle: minimum -> saddle -> minimum (only the first half when
    the other is not stored). ``images`` is ``(n_images, n_particles, dim)``, ``energies`` ``(n_images,)``
    in ε, ``s`` the arclength by minimum image normalised to [0, 1]."""

    saddle_id: int
    minimum_ids: list[int]
    path_ids: list[int]
    images: np.ndarray
    energies: np.ndarray
    s: np.ndarray
    saddle_index: int

    @property
    def barriers(self) -> list[float]:
        """E_saddle - E_minimum from each end of the path."""
        top = float(self.energies[self.saddle_index])
        ends = [self.energies[0]] + ([self.energies[-1]] if len(self.minimum_ids) == 2 else [])
        return [top - float(e) for e in ends]


def _positive_id(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise HydraInputError(f"{what} must be an integer >= 1, got {value!r}")
    return int(value)


class Network:
    """A read-only view of the exploration database at ``url``. Open with :func:`open`; close with
    :meth:`close` or a ``with`` block. ``run`` arguments may be omitted when the database holds one run."""

    def __init__(self, url: str) -> None:
        from .store import open_db

        if not isinstance(url, str) or "://" not in url:
            raise HydraInputError(f"url must be a SQLAlchemy URL such as sqlite:///hydra.db or "
                                  f"postgresql+psycopg://user@host/db, got {url!r}")
        self.url = url
        self._db = open_db(url, create=False, write=False)

    def __enter__(self) -> "Network":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._db.dispose()

    def __repr__(self) -> str:
        return f"Network({self._db.url.render_as_string(hide_password=True)!r})"

    # -- runs --------------------------------------------------------------------------------------
    def runs(self) -> Records:
        """Every run in the database, ascending id."""
        from .store.read import list_runs

        names = [f.name for f in dataclasses.fields(RunRecord)]
        return Records(RunRecord(**{n: r.get(n) for n in names}) for r in list_runs(self._db))

    def run_id(self, run: int | None = None) -> int:
        """``run`` checked against the database; without one, the database's only run."""
        from .store.runs import select_run

        if run is not None:
            run = _positive_id(run, "run")
        found = self._db.read(select_run, run)
        if found is None:
            raise HydraRuntimeError(f"{self.url} holds no run yet; start one with `hydra-db explore`")
        return int(found.id)

    # -- listings ----------------------------------------------------------------------------------
    def minima(self, run: int | None = None, *, where: str | None = None, order_by: str | None = None,
               limit: int | None = None, with_coords: bool = True) -> Records:
        """Minima of ``run`` as :class:`MinimumRecord`. ``where``: e.g. ``"energy<0.4, depth<=2"`` over the
        columns in ``hydra_db.store.listing.LISTED_COLUMNS["minima"]``; ``order_by``: a column, ``-column``
        for descending (default id); ``limit``: at most this many (None: all)."""
        return self._listing("minima", run, where, order_by, limit, with_coords)

    def saddles(self, run: int | None = None, *, where: str | None = None, order_by: str | None = None,
                limit: int | None = None, with_coords: bool = True) -> Records:
        """Saddles of ``run`` as :class:`SaddleRecord`; the arguments as in :meth:`minima` (columns:
        ``LISTED_COLUMNS["saddles"]``, which include ``barrier``)."""
        return self._listing("saddles", run, where, order_by, limit, with_coords)

    def _listing(self, kind: str, run, where, order_by, limit, with_coords) -> Records:
        from .store.listing import check_listing, list_states

        check_listing(kind, where, order_by, limit)  # before the run: a bad filter is named even on an empty database
        if not isinstance(with_coords, bool):
            raise HydraInputError(f"with_coords must be True or False, got {with_coords!r}")
        run_id = self.run_id(run)
        rows, _ = list_states(self._db, kind, run_id, where, order_by, limit, with_coords)
        return Records(_record(kind, run_id, row) for row in rows)

    def to_pandas(self, run: int | None = None, *, with_coords: bool = False) -> dict:
        """``{"runs": DataFrame, "minima": DataFrame, "saddles": DataFrame}`` of ``run`` (needs pandas)."""
        return {"runs": self.runs().to_pandas(),
                "minima": self.minima(run, with_coords=with_coords).to_pandas(),
                "saddles": self.saddles(run, with_coords=with_coords).to_pandas()}

    # -- paths and the graph -----------------------------------------------------------------------
    def path(self, saddle_id: int, run: int | None = None) -> PathRecord:
        """The MEP through saddle ``saddle_id`` (of ``run`` when given)."""
        from .analysis.dbread import load_mep
        from .analysis.network import path_profile

        saddle_id = _positive_id(saddle_id, "saddle_id")
        if run is not None:
            run = _positive_id(run, "run")
        potential, images, energies, info = load_mep(self.url, saddle_id=saddle_id, run_id=run)
        profile = path_profile(potential, images, energies)
        return PathRecord(saddle_id=int(info["saddle_id"]), minimum_ids=[int(m) for m in info["minimum_ids"]],
                          path_ids=[int(p) for p in info["path_ids"]],
                          images=images.reshape(len(images), potential.n_particles, potential.dim),
                          energies=np.asarray(energies, dtype=np.float64), s=np.asarray(profile["s"]),
                          saddle_index=int(profile["saddle_index"]))

    def graph(self, run: int | None = None):
        """The run as a ``networkx.DiGraph``: the same node ids (``"m12"``, ``"s3"``) and attributes as
        ``hydra-db export --format json`` (hydra_db.store.read.iter_graph); edges run minimum -> saddle."""
        from .store.read import read_graph

        return read_graph(self._db, self.run_id(run))


def _record(kind: str, run_id: int, row: dict[str, Any]):
    from .store.arrays import from_bytes
    from .store.read import node_id

    blob = row.pop("coords", None)
    n, d = row.pop("n_particles", None), row.pop("dim", None)
    coords = None if blob is None else from_bytes(blob, (n, d))
    if kind == "minima":
        return MinimumRecord(node=node_id("minimum", row["id"]), run_id=run_id, coords=coords, **row)
    return SaddleRecord(node=node_id("saddle", row["id"]), run_id=run_id, coords=coords, **row)


def open(url: str | None = None) -> Network:  # noqa: A001 - the package's entry point, as hydra_db.open
    """Open the exploration database at ``url`` (a SQLAlchemy URL; default ``$HYDRA_DB_URL``) read-only."""
    if url is None:
        url = os.environ.get(DB_URL_ENV)
        if not url:
            raise HydraInputError(f"hydra_db.open: give a database URL or set {DB_URL_ENV}")
    return Network(url)
