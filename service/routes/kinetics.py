"""Kinetics of a run over HTTP: the numbers `hydra-db kinetics` prints, recomputed when the network grows."""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Annotated, Any, Callable, Literal

from fastapi import APIRouter, HTTPException, Query, Request
from pydantic import BaseModel, Field

from hydra_db.errors import HydraInputError
from hydra_db.kinetics import compute_kinetics, parse_ids
from hydra_db.kinetics.network import NetworkConflict, NotInNetwork
from hydra_db.store.harmonic import network_version, read_network

from ..deps import ReadDep, RunId, load_run
from ..schemas import Error
from .common import READ_RESPONSES, bad_param

router = APIRouter(tags=["kinetics"], responses={
    **READ_RESPONSES,
    404: {"model": Error, "description": "no such run; ids that are not minima of the run; B not reachable from A"},
    409: {"model": Error, "description": "A and B overlap, states without harmonic data (fill them in with "
                                         "`hydra-db db harmonic`), or rates beyond double precision at this T"}})

# Comma-separated integers, exactly: a request the schema admits is one the service parses.
ID_LIST = r"^[0-9]{1,18}( *, *[0-9]{1,18}){0,199}$"
IdList = Annotated[str, Query(max_length=4000, pattern=ID_LIST,
                              description="minimum ids, comma-separated (the number in the export's node id m<ID>)")]


class DominantPath(BaseModel):
    minima: list[int]
    saddles: list[int]
    ln_bottleneck_flux: float | None
    bottleneck_share: float | None


class KineticsOut(BaseModel):
    """The same fields as `hydra-db kinetics --json` (without KMC), plus the network version it was computed on."""

    run: int
    temperature: float
    model: str
    from_: list[int] = Field(alias="from")
    to: list[int]
    mfpt: float | None
    ln_mfpt: float
    rate_ab: float | None
    committor: dict[str, float]
    dominant_path: DominantPath
    n_minima: int
    n_saddles: int
    n_minima_stored: int
    dimension_mismatch: list[int]
    solver: str
    residual: float
    units: str
    network_version: list[int]

    model_config = {"populate_by_name": True}


class KineticsCache:
    """Answers keyed by the request and the run's network version (hydra_db.store.harmonic.network_version:
    state, edge and harmonic-data counts), so a grown network is recomputed, never served stale. LRU,
    thread-safe, at most ``size`` answers."""

    def __init__(self, size: int = 64) -> None:
        self._size = size
        self._items: OrderedDict[Any, dict] = OrderedDict()
        self._lock = threading.Lock()

    def get_or_compute(self, key, compute: Callable[[], dict]) -> dict:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
        value = compute()
        with self._lock:
            self._items[key] = value
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return value


def _http_error(exc: HydraInputError) -> HTTPException:
    """The CLI's message with its flags named as query parameters: 404 / 409 for what the stored network
    cannot answer (network.NotInNetwork / NetworkConflict), 422 for a bad parameter."""
    text = str(exc)
    for name in ("temperature", "from", "to", "model"):
        text = text.replace(f"--{name}", name)
    if isinstance(exc, NotInNetwork):
        return HTTPException(status_code=404, detail=text)
    if isinstance(exc, NetworkConflict):
        return HTTPException(status_code=409, detail=text)
    name = next((n for n in ("temperature", "from", "to", "model") if text.startswith(n)), "kinetics")
    return bad_param("query", name, text)


@router.get("/runs/{run}/kinetics", response_model=KineticsOut)
def get_kinetics(request: Request, read: ReadDep, run: RunId,
                 temperature: Annotated[float, Query(gt=0, allow_inf_nan=False,
                                                     description="temperature in units of epsilon (k_B = 1), > 0")],
                 source: Annotated[str, Query(alias="from", max_length=4000, pattern=ID_LIST,
                                              description="start minima: ids, comma-separated")],
                 to: IdList,
                 model: Annotated[Literal["htst", "overdamped"], Query(description="rate model")] = "htst") -> dict:
    """MFPT from A to B (start in A by harmonic population), rate_ab = 1/mfpt, the committor of every minimum of
    their part of the network and the dominant path, by sparse linear solves: the numbers of `hydra-db
    kinetics`. Recomputed when the run's network has grown (or harmonic data were filled in)."""
    try:
        a, b = parse_ids(source, "--from"), parse_ids(to, "--to")
    except HydraInputError as exc:
        raise _http_error(exc) from None
    run_id, version = read(lambda s: (load_run(s, run).id, network_version(s, run)))
    cache: KineticsCache = request.app.state.kinetics

    def compute() -> dict:
        minima, saddles = read_network(read.db, run_id)
        try:
            out = compute_kinetics(minima, saddles, temperature=temperature, source=a, sink=b, model=model, run_id=run_id)
        except HydraInputError as exc:
            raise _http_error(exc) from None
        return {**out, "network_version": list(version)}

    return cache.get_or_compute((run_id, float(temperature), tuple(a), tuple(b), model, version), compute)
