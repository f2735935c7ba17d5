"""Knee of a decreasing curve (Kneedle; Satopaa et al., ICDCS Workshops 2011), used for the basin radius.

The return fraction f(delta) of perturbed minima stays near 1 while delta is inside the basin and then
falls. After normalising both axes to [0, 1], the knee is the grid point farthest above the chord from the
first to the last point, i.e. the argmax of  x_n + y_n - 1  for a curve falling from (0, 1) to (1, 0).
"""

from __future__ import annotations

import numpy as np

from ..errors import HydraInputError


def check_grid(values, name: str, min_size: int = 2, positive: bool = True) -> np.ndarray:
    """A strictly increasing 1-D grid of finite numbers, or HydraInputError naming ``name``."""
    g = np.asarray(values, dtype=np.float64).ravel()
    if g.size < min_size:
        raise HydraInputError(f"{name} needs at least {min_size} values, got {g.size}")
    if not np.all(np.isfinite(g)):
        raise HydraInputError(f"{name} must hold finite numbers, got {g.tolist()}")
    if positive and np.any(g <= 0):
        raise HydraInputError(f"{name} must hold numbers > 0, got {g.tolist()}")
    if np.any(np.diff(g) <= 0):
        raise HydraInputError(f"{name} must be strictly increasing, got {g.tolist()}")
    return g


def find_knee(x, y) -> int | None:
    """Index of the knee of the decreasing curve y(x), or None if y does not fall.

    x must be strictly increasing; y may be noisy. Ties go to the smaller x (the conservative side).
    """
    x = check_grid(x, "knee x grid", min_size=3, positive=False)
    y = np.asarray(y, dtype=np.float64).ravel()
    if y.shape != x.shape:
        raise HydraInputError(f"knee: x and y must have the same length, got {x.size} and {y.size}")
    if not np.all(np.isfinite(y)):
        return None
    span = y.max() - y.min()
    if span <= 0 or y[-1] >= y[0]:
        return None
    xn = (x - x[0]) / (x[-1] - x[0])
    yn = (y - y.min()) / span
    return int(np.argmax(xn + yn - 1.0))
