"""Property-based tests (hypothesis) of the pair kernels and of the string re-interpolation.

Kernels: V >= 0; the gradient is the derivative of the energy along random directions (central differences);
V is unchanged by wrapping positions by whole box lengths, and by a uniform periodic translation when nothing
is pinned. Re-interpolation (``hydra_db.engine.strings.reinterpolate``): linear re-sampling puts the images at
equal arclength along the input polyline (checked against an independent numpy implementation), keeps both
end points, is a fixed point on a string that is already equally spaced, and does not care on which periodic
image an input image sits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hydra_db.engine.strings import INTERP_CODES, reinterpolate
from hydra_db.potentials.softdisks import SoftDisks

pytestmark = pytest.mark.stress

PROPERTY = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def packing(n: int, phi: float, alpha: float, boundary: str, pinned, seed: int):
    rng = np.random.default_rng(seed)
    rel = np.where(np.arange(n) < n // 2, 1.4, 1.0)
    small = math.sqrt(phi / (math.pi * np.sum(rel**2)))
    radii = small * rel
    p = SoftDisks(radii, [1.0, 1.0], boundary=boundary, alpha=alpha, pinned=pinned)
    if boundary == "periodic":
        x = rng.uniform(0, 1, (n, 2))
    else:
        x = rng.uniform(radii[:, None], 1 - radii[:, None], (n, 2))
    return p, x.ravel()


systems = st.builds(
    packing,
    n=st.integers(10, 40),  # from 10 the periodic unit box always holds twice the contact range
    phi=st.floats(0.3, 0.95),
    alpha=st.sampled_from([2.0, 2.5, 3.0]),
    boundary=st.sampled_from(["periodic", "walls"]),
    pinned=st.sampled_from([None, []]),
    seed=st.integers(0, 2**31 - 1),
)


@PROPERTY
@given(systems)
def test_energy_is_non_negative_and_finite(case):
    p, x = case
    e, g = p.energy_gradient(x)
    assert e >= 0.0 and math.isfinite(e)
    assert np.all(np.isfinite(g))
    assert np.all(g[~p.free_mask] == 0.0)


@PROPERTY
@given(systems, st.integers(0, 2**31 - 1))
def test_gradient_is_the_directional_derivative(case, seed):
    p, x = case
    d = np.random.default_rng(seed).standard_normal(p.ndof)
    d[~p.free_mask] = 0.0
    d /= np.linalg.norm(d)
    h = 1e-6
    fd = (p.energy(x + h * d) - p.energy(x - h * d)) / (2 * h)
    an = float(p.gradient(x) @ d)
    # central difference error ~ h^2 V''' plus rounding; contacts switching on inside [x - h d, x + h d] add
    # O(h) for alpha = 2, so the tolerance scales with the gradient's size
    scale = max(1.0, float(np.max(np.abs(p.gradient(x)))))
    assert abs(fd - an) <= 1e-5 * scale


@PROPERTY
@given(systems, st.integers(0, 2**31 - 1))
def test_wrapping_by_box_lengths_changes_nothing(case, seed):
    p, x = case
    if not p.periodic:
        return
    shift = np.random.default_rng(seed).integers(-3, 4, size=p.ndof).astype(float)  # whole box lengths (L = 1)
    e0, g0 = p.energy_gradient(x)
    e1, g1 = p.energy_gradient(x + shift)
    assert e1 == pytest.approx(e0, rel=1e-11, abs=1e-14)
    np.testing.assert_allclose(g1, g0, rtol=0, atol=1e-10 * max(1.0, float(np.max(np.abs(g0)))))


@PROPERTY
@given(systems, st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))
def test_uniform_periodic_translation_changes_nothing_when_unpinned(case, tx, ty):
    p, x = case
    if not p.periodic or p.pinned:
        return
    moved = x + np.tile([tx, ty], p.n_particles)
    assert p.energy(moved) == pytest.approx(p.energy(x), rel=1e-10, abs=1e-13)


# -- re-interpolation ------------------------------------------------------------------------------------
def reference_equal_arclength(U: np.ndarray, m: int) -> np.ndarray:
    """m points at equal arclength along the polyline U (k, d), by np.interp per coordinate."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(U, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], m)
    return np.column_stack([np.interp(t, s, U[:, q]) for q in range(U.shape[1])])


def resample(X, m, period, interp="linear"):
    X = np.ascontiguousarray(X, dtype=np.float64)
    out = np.empty((m, X.shape[1]))
    reinterpolate(X, X.shape[0], m, np.ascontiguousarray(period, dtype=np.float64), INTERP_CODES[interp], out)
    return out


polylines = st.builds(
    lambda k, d, seed, scale: np.cumsum(np.random.default_rng(seed).uniform(0.01, 1.0, (k, 1))
                                        * np.random.default_rng(seed + 1).standard_normal((k, d)) * scale, axis=0),
    k=st.integers(2, 15), d=st.integers(1, 8), seed=st.integers(0, 2**30), scale=st.floats(1e-3, 0.05),
)


@PROPERTY
@given(polylines, st.integers(3, 25))
def test_linear_reinterpolation_is_equal_arclength(U, m):
    out = resample(U, m, np.zeros(U.shape[1]))
    np.testing.assert_allclose(out, reference_equal_arclength(U, m), rtol=0, atol=1e-12)


@PROPERTY
@given(polylines, st.integers(3, 25), st.sampled_from(["linear", "spline"]))
def test_reinterpolation_keeps_both_end_points(U, m, interp):
    out = resample(U, m, np.zeros(U.shape[1]), interp)
    np.testing.assert_allclose(out[0], U[0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(out[-1], U[-1], rtol=0, atol=1e-12)


@PROPERTY
@given(st.integers(3, 20), st.integers(1, 8), st.integers(0, 2**30), st.sampled_from(["linear", "spline"]))
def test_equally_spaced_straight_string_is_a_fixed_point(m, d, seed, interp):
    rng = np.random.default_rng(seed)
    a, b = rng.standard_normal(d), rng.standard_normal(d)
    X = a[None, :] + np.linspace(0, 1, m)[:, None] * (b - a)[None, :]
    once = resample(X, m, np.zeros(d), interp)
    np.testing.assert_allclose(once, X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(resample(once, m, np.zeros(d), interp), X, rtol=0, atol=1e-12)


@PROPERTY
@given(polylines, st.integers(3, 25))
def test_repeated_linear_reinterpolation_never_lengthens_the_string(U, m):
    # (exact idempotence holds for an equally spaced string, tested above; a bent polyline re-sampled again moves
    # by its corner cutting) the re-sampled string is never longer than the input, since chords are shorter than
    # arcs, and a second pass keeps the length non-increasing and the end points fixed
    period = np.zeros(U.shape[1])
    once = resample(U, m, period)
    twice = resample(once, m, period)
    length = lambda Y: float(np.sum(np.linalg.norm(np.diff(Y, axis=0), axis=1)))  # noqa: E731
    assert length(once) <= length(U) + 1e-12
    assert length(twice) <= length(once) + 1e-12
    np.testing.assert_allclose(twice[[0, -1]], once[[0, -1]], rtol=0, atol=1e-12)


@PROPERTY
@given(polylines, st.integers(3, 25), st.integers(0, 2**30))
def test_reinterpolation_ignores_periodic_images_of_inputs(U, m, seed):
    # images shifted by whole box lengths (box 1 per coordinate) give the same unwrapped string
    period = np.ones(U.shape[1])
    U = U - np.floor(U[0])  # first image in the primary box
    shifted = U + np.random.default_rng(seed).integers(-2, 3, size=U.shape).astype(float)
    shifted[0] = U[0]  # image 0 is the anchor of the unwrapped chain
    if np.any(np.abs(np.diff(U, axis=0)) >= 0.5):
        return  # a step longer than half the box is not a minimum-image step
    np.testing.assert_allclose(resample(shifted, m, period), resample(U, m, period), rtol=0, atol=1e-11)
