"""Typed results of the engine (scipy ``OptimizeResult`` in spirit, but frozen dataclasses).

Every result carries ``status`` (one of :class:`Status`), ``message``, ``success``, work counters
(``steps``, ``grad_calls``) and ``wall_s``. A numerical failure is a status with its reason, never an
exception. ``to_dict()`` gives plain JSON-able data (arrays become nested lists).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..vocabulary import Status  # defined with the stored vocabularies; re-exported here for the engine


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if dataclasses.is_dataclass(value):
        return value.to_dict() if hasattr(value, "to_dict") else dataclasses.asdict(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class _ResultMixin:
    def to_dict(self) -> dict[str, Any]:
        d = {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}
        d["success"] = self.success
        return d

    @property
    def success(self) -> bool:
        return self.status == Status.CONVERGED


@dataclass(frozen=True)
class Verification(_ResultMixin):
    """Index of a stationary point from the free-DOF Hessian.

    ``n_zero`` counts eigenvalues with |lambda| <= ``zero_tol`` (scale-aware); zero modes are neither negative
    nor positive. ``n_rattler_dof`` is the number of free DOF belonging to rattlers (true zero modes).
    """

    status: str
    message: str
    expected_index: int
    n_negative: int
    n_zero: int
    n_positive: int
    n_rattler_dof: int
    grad_max: float
    zero_tol: float
    # all free-DOF eigenvalues, ascending (dense); above the sparse crossover the lowest few, then max |lambda|
    eigenvalues: np.ndarray
    lowest_mode: np.ndarray | None = None  # unit eigenvector (ndof, 0 on pinned DOF) of the lowest eigenvalue; None for index 0
    # sum of ln(lambda) over the positive non-zero modes (harmonic prefactor); None when the zero modes are not
    # the expected ones (None, not NaN: results carry no NaN)
    ln_prod_eig: float | None = None
    unstable_eig: float | None = None  # the lowest (negative) eigenvalue when there is one, else None

    @property
    def ok(self) -> bool:
        return self.status == Status.CONVERGED

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["ok"] = self.ok
        return d


@dataclass(frozen=True)
class MinimizeResult(_ResultMixin):
    """A descent to a local minimum."""

    status: str
    message: str
    x: np.ndarray  # full positions (pinned included)
    energy: float
    grad_max: float  # max |grad V| over free DOF
    steps: int
    grad_calls: int
    wall_s: float
    verification: Verification | None = None

    @property
    def n_negative(self) -> int:
        return -1 if self.verification is None else self.verification.n_negative

    @property
    def n_zero(self) -> int:
        return -1 if self.verification is None else self.verification.n_zero


@dataclass(frozen=True)
class DescentResult(_ResultMixin):
    """Descent from a saddle along its unstable mode to the next minimum; ``path`` is the descent half of the MEP
    (saddle first, minimum last), ``mep_images`` images equally spaced in (minimum-image) arclength."""

    status: str
    message: str
    minimum: np.ndarray
    energy: float
    grad_max: float
    path: np.ndarray
    path_energies: np.ndarray
    steps: int
    grad_calls: int
    wall_s: float
    n_negative: int
    n_zero: int
    eigenvalues: np.ndarray  # lowest few free-DOF eigenvalues at the minimum
    ln_prod_eig: float | None = None  # harmonic data of the minimum's verification (Verification.ln_prod_eig)


@dataclass(frozen=True)
class ClimbResult(_ResultMixin):
    """One climbing string: its saddle, the climb half of the MEP (x_min first, saddle last), the unstable mode."""

    status: str
    message: str
    seed: int
    method: str
    # full positions, pinned included, continuous with ``path`` (periodic coordinates may be unwrapped: use
    # potential.wrap to store them); the last climbing image when the climb failed (never NaN)
    saddle: np.ndarray
    energy: float
    grad_max: float
    path: np.ndarray  # (n_images, ndof), x_min first, saddle last
    path_energies: np.ndarray
    unstable_mode: np.ndarray  # unit vector (ndof), oriented away from x_min
    n_cuts: int
    steps: int
    grad_calls: int
    wall_s: float
    n_negative: int
    n_zero: int
    eigenvalues: np.ndarray  # lowest few free-DOF eigenvalues at the saddle
    linked: bool
    link_distance: float  # distance from x_min of the minimum reached descending towards the origin
    refine_steps: int = 0
    climb_steps: int = 0
    link_grad_calls: int = 0
    timings: dict = field(default_factory=dict)
    # status known_saddle: the index into ``known_saddles`` of the saddle the string was heading into
    known_saddle: int = -1
    # harmonic data of the saddle's verification (Verification.ln_prod_eig / unstable_eig); None without one
    ln_prod_eig: float | None = None
    unstable_eig: float | None = None
    # fast, params.bridge_unlinked: the verified saddle the first string reached, whose descent towards the origin
    # ended in another minimum, when a second string aimed at that minimum found ``saddle``; else None
    unlinked_saddle: np.ndarray | None = None


@dataclass(frozen=True)
class StringRecord(_ResultMixin):
    """What one string of a Hydra step did: status, which unique saddle (index into saddles) it found."""

    index: int
    seed: int
    status: str
    message: str
    saddle: int | None
    energy: float | None
    steps: int
    grad_calls: int
    wall_s: float


@dataclass(frozen=True)
class HydraStepResult(_ResultMixin):
    """One Hydra step without a database: minima (minima[0] = start), unique saddles with their links."""

    status: str
    message: str
    minima: list  # list of dict(energy, coords (ndof,), grad_max, n_negative, n_zero)
    saddles: list  # list of dict(energy, coords, n_negative, grad_max, linked, minima=[0, j], climb_path, descent_path, ...)
    strings: list  # list of StringRecord
    wall_s: float
    grad_calls: int
