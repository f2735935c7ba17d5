"""PATHSAMPLE's database files: min.data, ts.data, points.min, points.ts (writer layout and a reader).

The layout is the one PATHSAMPLE (D. J. Wales, https://www-wales.ch.cam.ac.uk/PATHSAMPLE/) writes and pele
reads (pele/utils/optim_compatibility.py: ``read_min_data``, ``OptimDBConverter``, ``read_points_min_ts``):

* ``min.data``: one line per minimum: energy, ln prod(lambda) ("fvib": sum of ln of the Hessian eigenvalues
  over the non-zero modes), point-group order, and the three principal moments of inertia;
* ``ts.data``: one line per transition state: energy, fvib, point-group order, the 1-based line numbers in
  min.data of its two minima, and the three moments of inertia;
* ``points.min`` / ``points.ts``: the coordinates as raw float64 records of ndof values each, one record per
  line of min.data / ts.data, no header (Fortran direct access, ``RECL`` = ndof doubles); written in the
  machine's byte order (little-endian here), what pele's reader assumes by default (``endianness="="``).

hydra-db writes minima lowest energy first (ties by database id), point-group order 1 and moments 1 1 1
(soft disks have no point-group symmetry in use and no rotations in a periodic box), and ndof =
n_particles * dim values per record (2 per disk in 2-D, not PATHSAMPLE's 3 per atom). ``hydra_ids.min`` /
``hydra_ids.ts`` (not read by PATHSAMPLE) give the database id of each line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

FILES = ("min.data", "ts.data", "points.min", "points.ts")
ID_FILES = ("hydra_ids.min", "hydra_ids.ts")
POINT_GROUP_ORDER = 1
MOMENTS = (1.0, 1.0, 1.0)


def min_line(energy: float, fvib: float) -> str:
    return f"{energy!r:>24} {fvib!r:>24} {POINT_GROUP_ORDER:6d} " + " ".join(f"{m!r}" for m in MOMENTS) + "\n"


def ts_line(energy: float, fvib: float, min1: int, min2: int) -> str:
    """``min1``/``min2``: 1-based line numbers in min.data."""
    return (f"{energy!r:>24} {fvib!r:>24} {POINT_GROUP_ORDER:6d} {min1:8d} {min2:8d} "
            + " ".join(f"{m!r}" for m in MOMENTS) + "\n")


@dataclass
class PathsampleData:
    """What :func:`read_pathsample` reads back: per minimum (energy, fvib, pg order), per TS (energy, fvib,
    pg order, 0-based minimum indices), coordinates (n, ndof)."""

    min_energy: np.ndarray
    min_fvib: np.ndarray
    min_pgorder: np.ndarray
    ts_energy: np.ndarray
    ts_fvib: np.ndarray
    ts_pgorder: np.ndarray
    ts_minima: np.ndarray  # (n_ts, 2), 0-based indices into the minima
    min_coords: np.ndarray
    ts_coords: np.ndarray


def read_pathsample(directory: str, ndof: int) -> PathsampleData:
    """Read the four files as pele's OptimDBConverter does (whitespace columns; raw float64 points)."""
    def table(name):
        with open(os.path.join(directory, name)) as fh:
            return [line.split() for line in fh if line.strip()]

    mins, tss = table("min.data"), table("ts.data")

    def points(name, n):
        x = np.fromfile(os.path.join(directory, name), dtype=np.dtype("=d"))
        if x.size != n * ndof:
            raise ValueError(f"{name}: {x.size} doubles, expected {n} records of {ndof}")
        return x.reshape(n, ndof)

    return PathsampleData(
        min_energy=np.array([float(r[0]) for r in mins]), min_fvib=np.array([float(r[1]) for r in mins]),
        min_pgorder=np.array([int(r[2]) for r in mins]),
        ts_energy=np.array([float(r[0]) for r in tss]), ts_fvib=np.array([float(r[1]) for r in tss]),
        ts_pgorder=np.array([int(r[2]) for r in tss]),
        ts_minima=np.array([[int(r[3]) - 1, int(r[4]) - 1] for r in tss], dtype=np.int64).reshape(-1, 2),
        min_coords=points("points.min", len(mins)), ts_coords=points("points.ts", len(tss)))
