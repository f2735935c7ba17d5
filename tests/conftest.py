"""Fixtures shared by the unit and integration tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

TWINS = Path(__file__).resolve().parent / "data" / "disks64_twin_saddles.json"


@pytest.fixture
def twin_saddles():
    """The measured case of issue 10 ("Identity"): two distinct saddles of disks N = 64, phi = 0.9, 0.008 apart,
    as ``(potential, x_min, (a, b))`` with a, b ``identity.CriticalPoint``. Coordinates as the fast method found
    them (the file's "source" says how); energies, gradients and the softest curvature are recomputed here from
    the coordinates."""
    from hydra_db.engine.verification import free_grad_max
    from hydra_db.identity import CriticalPoint
    from hydra_db.systems import get_system

    data = json.loads(TWINS.read_text())
    pot = get_system("disks", n=64, phi=0.9).potential
    points = []
    for sad in data["saddles"]:
        x = np.array(sad["coords"])
        energy, g = pot.energy_gradient(x)
        assert energy == pytest.approx(sad["energy"], rel=1e-12)
        points.append(CriticalPoint.of(x, energy, free_grad_max(pot, g), sad["eigenvalues"], sad["n_zero"]))
    return pot, np.array(data["x_min"]), tuple(points)
