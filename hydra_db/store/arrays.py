"""float64 arrays <-> raw bytes (little-endian), the storage format of every array column."""

from __future__ import annotations

import numpy as np

_DTYPE = np.dtype("<f8")


def to_bytes(a) -> bytes:
    return np.ascontiguousarray(a, dtype=_DTYPE).tobytes()


def from_bytes(b: bytes | None, shape: tuple[int, ...] | None = None) -> np.ndarray | None:
    """The array stored in ``b`` (a fresh writable copy), reshaped to ``shape`` when given."""
    if b is None:
        return None
    a = np.frombuffer(b, dtype=_DTYPE).astype(np.float64)
    return a.reshape(shape) if shape is not None else a
