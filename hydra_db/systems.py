"""Named systems and JSON system files: a potential plus a start configuration.

``get_system(name, **options)`` builds the named systems; ``system_from_spec`` / ``system_from_file`` read
the README's system-file format::

    {"kind": "soft_disks", "radii": [...], "box": [Lx, Ly], "boundary": "periodic" | "walls",
     "alpha": 2.0, "epsilon": 1.0, "pinned": [0], "positions": [[x, y], ...]}
    {"kind": "paper2d"}            {"kind": "muller_brown", "positions": [x, y]}

``System.spec()`` writes that format (with ``name`` and ``positions``) and round-trips exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .errors import HydraInputError
from .potentials.analytic import MullerBrown, Paper2D
from .potentials.base import Potential
from .potentials.softdisks import BOUNDARIES, SoftDisks, check_positions

SYSTEM_NAMES = ("paper24", "paper2d", "muller-brown", "muller_brown", "disks", "spheres")
KINDS = ("soft_disks", "paper2d", "muller_brown")

# Start points of the analytic surfaces: local minima found by BFGS (gtol 1e-13); tests re-check the
# gradient there. Paper2D: one of the two global minima of x^2 + y^2 + sin(pi x) + cos(pi y), E = -0.96435.
PAPER2D_START = (-0.41491159596520044, 0.8241812189556236)
# Mueller-Brown minimum A, E = -146.6995 (Mueller & Brown 1979 quote (-0.558, 1.442)).
MULLER_BROWN_START = (-0.5582236346245506, 1.4417258418158672)

DISKS_DEFAULTS = {"n": 32, "phi": 0.9, "size_ratio": 1.4, "alpha": 2.0, "boundary": "periodic", "seed": 0,
                  "epsilon": 1.0, "dim": 2}
# 3-D: phi is the volume fraction; the default 0.7 is above random close packing (~0.64 for spheres)
SPHERES_DEFAULTS = {"n": 32, "phi": 0.7, "size_ratio": 1.4, "alpha": 2.0, "boundary": "periodic", "seed": 0,
                    "epsilon": 1.0}


@dataclass(frozen=True, eq=False)
class System:
    """A potential with a start configuration (flat ``ndof`` positions)."""

    name: str
    potential: Potential
    start: np.ndarray

    def spec(self) -> dict[str, Any]:
        """JSON-able system file: ``system_from_spec(system.spec())`` rebuilds this system."""
        spec = dict(self.potential.spec())
        spec["name"] = self.name
        positions = np.asarray(self.start, dtype=np.float64).reshape(self.potential.n_particles, self.potential.dim)
        spec["positions"] = positions.tolist() if self.potential.n_particles > 1 else positions[0].tolist()
        return spec


def _make(name: str, potential: Potential, positions) -> System:
    start = check_positions(potential, positions).copy()
    start.setflags(write=False)
    return System(name=name, potential=potential, start=start)


def _reject_unknown(options: dict[str, Any], allowed: tuple[str, ...], what: str) -> None:
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise HydraInputError(f"unknown option(s) {unknown} for {what}; allowed: {list(allowed) or 'none'}")


def get_system(name: str, **options: Any) -> System:
    """A named system: ``paper24``, ``paper2d``, ``muller-brown`` (alias ``muller_brown``), ``disks`` or
    ``spheres``.

    ``disks`` options: n (number of particles), phi (packing fraction: area fraction in 2-D, volume in 3-D),
    size_ratio (large/small radius, default 1.4; the first n//2 particles are large), alpha (2.0), boundary
    ("periodic"), epsilon (1.0), dim (2), seed (0). The box is the unit square/cube and the radii are
    scaled so that sum(volume of disks) / volume of box = phi. Positions are uniform random from
    ``numpy.random.default_rng(seed)`` (inside [R_i, 1 - R_i] for walled boxes).

    ``spheres``: the same packing in 3-D (the unit cube; phi the volume fraction, default 0.7, n 32), with
    the options of ``disks`` except dim.
    """
    if name == "paper24":
        _reject_unknown(options, (), "paper24")
        return _paper24()
    if name == "paper2d":
        _reject_unknown(options, (), "paper2d")
        return _make("paper2d", Paper2D(), PAPER2D_START)
    if name in ("muller-brown", "muller_brown"):
        _reject_unknown(options, (), name)
        return _make("muller-brown", MullerBrown(), MULLER_BROWN_START)
    if name == "disks":
        _reject_unknown(options, tuple(DISKS_DEFAULTS), "disks")
        return random_disks(**{**DISKS_DEFAULTS, **options})
    if name == "spheres":
        _reject_unknown(options, tuple(SPHERES_DEFAULTS), "spheres")
        return random_disks(**{**SPHERES_DEFAULTS, **options}, dim=3)
    raise HydraInputError(f"unknown system {name!r}; allowed names: {list(SYSTEM_NAMES)}")


def _paper24() -> System:
    text = resources.files("hydra_db").joinpath("data", "paper24.json").read_text()
    spec = json.loads(text)
    # the data file carries provenance notes beside the system-file keys
    spec = {k: v for k, v in spec.items() if k in _SOFT_DISK_KEYS}
    spec["name"] = "paper24"
    return system_from_spec(spec)


def _int_option(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < minimum:
        raise HydraInputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def random_disks(n: int, phi: float, size_ratio: float = 1.4, alpha: float = 2.0, boundary: str = "periodic",
                 seed: int | np.random.Generator = 0, epsilon: float = 1.0, dim: int = 2) -> System:
    """A bidisperse random packing in the unit box (see :func:`get_system`)."""
    n = _int_option(n, "n", 2)
    dim = _int_option(dim, "dim", 2)
    if dim not in (2, 3):
        raise HydraInputError(f"dim must be 2 or 3, got {dim}")
    try:
        phi_f = float(phi)
        ratio = float(size_ratio)
    except (TypeError, ValueError):
        raise HydraInputError(f"phi and size_ratio must be numbers, got phi={phi!r}, size_ratio={size_ratio!r}") from None
    if not (math.isfinite(phi_f) and 0.0 < phi_f < 2.0):
        raise HydraInputError(f"phi (packing fraction) must be in (0, 2), got {phi!r}")
    if not (math.isfinite(ratio) and ratio >= 1.0):
        raise HydraInputError(f"size_ratio must be >= 1, got {size_ratio!r}")
    if boundary not in BOUNDARIES:
        raise HydraInputError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    n_large = n // 2
    relative = np.r_[np.full(n_large, ratio), np.ones(n - n_large)]
    unit_volume = math.pi if dim == 2 else 4.0 * math.pi / 3.0
    small = (phi_f / (unit_volume * np.sum(relative**dim))) ** (1.0 / dim)
    radii = small * relative
    potential = SoftDisks(radii, [1.0] * dim, boundary=boundary, alpha=alpha, epsilon=epsilon)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(_int_option(seed, "seed", 0))
    if boundary == "periodic":
        positions = rng.uniform(0.0, 1.0, size=(n, dim))
    else:
        positions = rng.uniform(radii[:, None], 1.0 - radii[:, None], size=(n, dim))
    tag = f"{'disks' if dim == 2 else 'spheres'}(n={n}, phi={phi_f:g}, size_ratio={ratio:g}, alpha={potential.alpha:g}, boundary={boundary}, seed={seed})"
    return _make(tag, potential, positions)


# -- system files ------------------------------------------------------------------------------
_SOFT_DISK_KEYS = ("kind", "name", "radii", "box", "boundary", "alpha", "epsilon", "pinned", "positions")
_ANALYTIC_KEYS = ("kind", "name", "positions")


def _require(spec: dict, key: str, what: str):
    if key not in spec:
        raise HydraInputError(f"system file: missing key {key!r} ({what})")
    return spec[key]


def _number_list(value: Any, key: str) -> list:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise HydraInputError(f"system file: {key!r} must be a list of numbers, got {value!r:.80}")
    return value


def system_from_spec(spec: dict[str, Any]) -> System:
    """Build a System from a system-file dict (see module docstring)."""
    if not isinstance(spec, dict):
        raise HydraInputError(f"system file must hold a JSON object, got {type(spec).__name__}")
    kind = _require(spec, "kind", f"one of {list(KINDS)}")
    if kind == "muller-brown":
        kind = "muller_brown"
    if kind not in KINDS:
        raise HydraInputError(f"system file: unknown kind {kind!r}; allowed: {list(KINDS)}")
    name = spec.get("name", kind)
    if not isinstance(name, str):
        raise HydraInputError(f"system file: 'name' must be a string, got {name!r}")
    if kind == "soft_disks":
        _reject_unknown(spec, _SOFT_DISK_KEYS, "a soft_disks system file")
        radii = _number_list(_require(spec, "radii", "list of particle radii"), "radii")
        box = _number_list(_require(spec, "box", "list of 2 or 3 box side lengths"), "box")
        boundary = spec.get("boundary", "periodic")
        pinned = spec.get("pinned")
        if pinned is not None and not isinstance(pinned, list):
            raise HydraInputError(f"system file: 'pinned' must be a list of particle indices, got {pinned!r}")
        for key in ("alpha", "epsilon"):
            if key in spec and (isinstance(spec[key], bool) or not isinstance(spec[key], (int, float))):
                raise HydraInputError(f"system file: {key!r} must be a number, got {spec[key]!r}")
        potential = SoftDisks(radii, box, boundary=boundary, alpha=spec.get("alpha", 2.0),
                              epsilon=spec.get("epsilon", 1.0), pinned=pinned)
        positions = _require(spec, "positions", f"list of {len(radii)} [x, y{', z' if len(box) == 3 else ''}] positions")
    else:
        _reject_unknown(spec, _ANALYTIC_KEYS, f"a {kind} system file")
        potential = Paper2D() if kind == "paper2d" else MullerBrown()
        default = PAPER2D_START if kind == "paper2d" else MULLER_BROWN_START
        positions = spec.get("positions", list(default))
    try:
        arr = np.array(positions, dtype=np.float64)
    except (TypeError, ValueError):
        raise HydraInputError(f"system file: 'positions' must be a list of numbers or [x, y] lists, got {positions!r:.80}") from None
    if arr.size != potential.ndof:
        raise HydraInputError(
            f"system file: 'positions' must hold {potential.n_particles} positions of {potential.dim} coordinates, got shape {arr.shape}"
        )
    return _make(name, potential, arr.reshape(potential.n_particles, potential.dim))


def system_from_file(path: str | Path) -> System:
    """Read a JSON system file."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise HydraInputError(f"system file {str(p)!r} does not exist") from None
    except OSError as exc:
        raise HydraInputError(f"system file {str(p)!r} cannot be read: {exc}") from None
    try:
        spec = json.loads(text)
    except json.JSONDecodeError as exc:
        raise HydraInputError(f"system file {str(p)!r} is not valid JSON: {exc}") from None
    return system_from_spec(spec)
