"""What the compiled loops need from a potential: its numba kernel and the period of each coordinate."""

from __future__ import annotations

import numpy as np

from ..errors import HydraInputError


def kernel_of(potential):
    """``(fn, args)`` of the potential's nopython kernel ``fn(X, E, G, args)`` (see ``Potential.numba_kernel``)."""
    try:
        return potential.numba_kernel()
    except NotImplementedError:
        raise HydraInputError(f"potential {type(potential).__name__} has no numba_kernel(); the engine needs one") from None


def period_of(potential) -> np.ndarray:
    """(ndof,) box side per coordinate where the system is periodic, 0 elsewhere (as potential.displacement)."""
    if getattr(potential, "periodic", False) and getattr(potential, "box", None) is not None:
        return np.tile(np.asarray(potential.box, dtype=np.float64), potential.n_particles)
    return np.zeros(potential.ndof)
