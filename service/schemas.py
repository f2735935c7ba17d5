"""Response (and request) models of the HTTP API. Routes return these, never ORM rows.

Floats that may be NaN/inf in the database are sent as null (JSON has neither); ``Finite`` marks them.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal, Optional

from pydantic import Field

# A contact: the two particle indices. A list of length 2 rather than a tuple: a tuple's OpenAPI 3.1 schema
# (prefixItems) was read as an invalid 3.0 tuple schema by schemathesis when the package is installed (not editable), as CI does.
Contact = Annotated[list[int], Field(min_length=2, max_length=2)]

# the status schema is the store's (one schema for `hydra-db status --json` and /status)
from hydra_db import vocabulary
from hydra_db.store.status import (Finite, MinimaCounts, Model, StatusOut, StringStats, Throughput,
                                   ThroughputBin, WorkerOut)


MinimumState = vocabulary.MinimumState  # one vocabulary: the stored column's, with its CHECK constraint


class Error(Model):
    detail: str = Field(description="what went wrong, naming the parameter or the missing object")


class Health(Model):
    status: Literal["ok"]
    database: Literal["ok", "unavailable"]
    writable: bool = Field(description="true when the state-changing endpoints are mounted (a token was given)")
    version: str


class RunOut(Model):
    id: int
    system: str = Field(description="system name (paper24, paper2d, disks, ...)")
    system_spec: dict[str, Any] = Field(description="the potential's spec (kind, radii, box, boundary, pinned, ...)")
    ndof: Optional[int] = Field(description="coordinates per configuration (n_particles * dim), null before the first minimum")
    parameters: dict[str, Any] = Field(description="HSM parameters (HSMParams.to_dict())")
    method: str
    seed: int
    state: str = Field(description="running, paused or done")
    explore_order: str
    max_minima: Optional[int]
    max_energy: Finite
    max_depth: Optional[int]
    created_at: dt.datetime


class MinimumSummary(Model):
    id: int
    energy: Finite
    state: MinimumState
    depth: int
    n_rattlers: int
    contact_hash: str
    created_at: dt.datetime


class Page(Model):
    limit: int
    next_after: Optional[str] = Field(description="pass as `after` to get the next page; null on the last page")


class MinimaPage(Page):
    items: list[MinimumSummary]


class Neighbour(Model):
    saddle_id: int
    saddle_energy: Finite
    barrier: Finite = Field(description="E_saddle - E_this")
    minimum_id: Optional[int] = Field(description="the minimum on the other side, null if the descent has not reached one")
    barrier_back: Finite = Field(description="E_saddle - E_other")
    path_id: Optional[int] = Field(description="half-path from this minimum to the saddle")


class MinimumDetail(MinimumSummary):
    coords: list[float]
    n_particles: int
    dim: int
    contacts: list[Contact] = Field(description="pairs of particles in contact (rattlers excluded)")
    rattlers: list[int]
    eigenvalues: list[Finite] = Field(description="lowest Hessian eigenvalues, ascending")
    n_negative: Optional[int]
    n_zero: Optional[int]
    grad_max: Finite
    found_by_saddle_id: Optional[int]
    neighbours: list[Neighbour]


class SaddleSummary(Model):
    id: int
    energy: Finite
    minima: list[int] = Field(description="the minima its descents reached (origin first)")
    descent_state: str
    n_negative: Optional[int]
    created_at: dt.datetime


class SaddlesPage(Page):
    items: list[SaddleSummary]


class SaddleDetail(SaddleSummary):
    coords: list[float]
    n_particles: int
    dim: int
    contacts: list[Contact]
    rattlers: list[int]
    eigenvalues: list[Finite]
    n_zero: Optional[int]
    grad_max: Finite
    found_from_minimum_id: Optional[int]
    barriers: list[Finite] = Field(description="E_saddle - E_minimum for each of `minima`")
    path_id: Optional[int] = Field(description="a half-path of this saddle; /paths/{path_id} gives the whole MEP")
    path_ids: list[int]


class PathOut(Model):
    id: int
    saddle_id: int
    minima: list[int] = Field(description="start minimum, then the other end when that half is stored")
    half_ids: list[int] = Field(description="the stored half-paths joined here")
    n_images: int
    saddle_index: int = Field(description="index of the saddle image")
    s: list[float] = Field(description="reaction coordinate: arclength (minimum image) normalised to [0, 1]")
    arclength: float = Field(description="total arclength before normalisation")
    energies: list[Finite]
    images: list[list[float]]


class NetworkMinimum(Model):
    id: int
    energy: Finite
    state: MinimumState
    xy: Optional[tuple[float, float]] = Field(description="the coordinates, for 2-D surfaces only")


class NetworkSaddle(Model):
    id: int
    energy: Finite
    minima: list[int]
    xy: Optional[tuple[float, float]]


class NetworkOut(Model):
    total_minima: int
    total_saddles: int
    truncated: bool = Field(description="true when only the lowest `max_minima` minima are included")
    minima: list[NetworkMinimum]
    saddles: list[NetworkSaddle] = Field(description="saddles whose minima are all included")


class TreeNode(Model):
    id: int
    parent: Optional[int]
    level: int = Field(description="index into `levels`; -1 for a leaf (a minimum)")
    energy: float
    x: float
    bend: Optional[float] = Field(description="the line from this node runs straight up to this energy, then to the parent")
    minimum_id: Optional[int] = Field(description="for a leaf, its minimum")
    size: int = Field(description="minima in this basin")


class DisconnectivityOut(Model):
    levels: list[float]
    n_minima: int
    total_minima: int
    truncated: bool
    left_out: int = Field(description="drawn minima not joined to the lowest one by stored saddles (component=lowest)")
    nodes: list[TreeNode]


class SurfaceOut(Model):
    x: list[float]
    y: list[float]
    energy: list[list[Finite]] = Field(description="energy[j][i] at (x[i], y[j])")


class RouteStep(Model):
    from_minimum: int
    saddle_id: int
    to_minimum: int
    saddle_energy: float
    barrier: float = Field(description="E_saddle - E_from")
    barrier_back: float = Field(description="E_saddle - E_to")


class RouteOut(Model):
    source: int
    target: int
    minima: list[int]
    steps: list[RouteStep]
    highest_saddle_energy: Optional[float] = Field(description="the minimax value: lowest possible highest saddle on any path")
    max_barrier: Optional[float] = Field(description="largest single forward barrier along the route")


# -- requests of the state-changing endpoints --------------------------------------------------------
class RunCreate(Model):
    system: Literal["paper24", "paper2d", "muller-brown", "disks"] = Field(description="named system (hydra_db.systems.get_system)")
    system_options: dict[str, Any] = Field(default_factory=dict, description="options of get_system, e.g. for disks: n, phi, size_ratio, alpha, boundary, seed")
    parameters: dict[str, Any] = Field(default_factory=dict, description="HSM parameters overriding Table 1 (HSMParams fields)")
    seed: int = Field(0, ge=0, le=2**62)
    order: vocabulary.ExploreOrder = vocabulary.ExploreOrder.BFS
    max_minima: Optional[int] = Field(None, ge=1, le=10**9, description="stop after opening this many minima")
    max_energy: Optional[float] = Field(None, allow_inf_nan=False, description="explore only minima at or below this energy")
    max_depth: Optional[int] = Field(None, ge=0, le=10**6)


class ActionResult(Model):
    run_id: int
    state: str
    detail: str


# -- the paper's questions: saturation of the saddle count, barriers (routes/landscape.py) --------------------
class Curve(Model):
    strings: list[int] = Field(description="strings launched (x)")
    saddles: list[float] = Field(description="distinct saddles found by then (y); a mean over minima in `mean`")


class MinimumCurve(Curve):
    minimum_id: int
    energy: float


class SaturationOut(Model):
    """Distinct saddles against strings launched (the paper's efficiency analysis, Sec. 4.3, live)."""

    strings: int = Field(description="strings launched in the run (string attempts stored)")
    distinct_saddles: int = Field(description="distinct saddles those strings reached")
    run: Curve = Field(description="over the run, strings in the order their results were stored (thinned to "
                                   "at most `points` points, the last one kept)")
    mean: Curve = Field(description="per minimum, averaged over the minima with at least K strings: K against the "
                                    "mean distinct saddles among their first K")
    mean_minima: list[int] = Field(description="how many minima the mean at each K is over")
    minima: list[MinimumCurve] = Field(description="per-minimum curves of the minima with the most strings "
                                                   "(at most `max_minima`)")
    total_minima: int = Field(description="minima with at least one string")


class BarriersOut(Model):
    """Histogram of the barriers E_saddle - E_minimum over every minimum-saddle edge, in ε."""

    unit: Literal["ε"] = "ε"
    n: int = Field(description="edges counted")
    bin_edges: list[float] = Field(description="len(counts) + 1 bin edges (ε)")
    counts: list[int]
    min: Finite = None
    median: Finite = None
    max: Finite = None


__all__ = ["Finite", "MinimumState", "MinimaCounts", "StatusOut", "StringStats", "Throughput", "ThroughputBin",
           "WorkerOut", "Error", "Health", "RunOut", "MinimumSummary", "Page", "MinimaPage", "Neighbour", "MinimumDetail", "SaddleSummary", "SaddlesPage", "SaddleDetail", "PathOut", "NetworkMinimum", "NetworkSaddle", "NetworkOut", "TreeNode", "DisconnectivityOut", "SurfaceOut", "RouteStep", "RouteOut", "RunCreate", "ActionResult",
           "Curve", "MinimumCurve", "SaturationOut", "BarriersOut"]
