"""Rates on the stored Mueller-Brown network against the formulas evaluated on its analytic Hessian, which
this test computes itself (Mueller & Brown, Theor. Chim. Acta 53, 75 (1979): the published parameters,
differentiated by hand here, independently of hydra_db.potentials and hydra_db.engine)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hydra_db.kinetics import build_network

from .conftest import read

# Mueller & Brown (1979), Table: V(x, y) = sum_k A_k exp(a_k (x - x_k)^2 + b_k (x - x_k)(y - y_k) + c_k (y - y_k)^2)
A = (-200.0, -100.0, -170.0, 15.0)
a = (-1.0, -1.0, -6.5, 0.7)
b = (0.0, 0.0, 11.0, 0.6)
c = (-10.0, -10.0, -6.5, 0.7)
X0 = (1.0, 0.0, -0.5, -1.0)
Y0 = (0.0, 0.5, 1.5, 1.0)


def energy_and_hessian(x: float, y: float) -> tuple[float, np.ndarray]:
    e, H = 0.0, np.zeros((2, 2))
    for Ak, ak, bk, ck, xk, yk in zip(A, a, b, c, X0, Y0):
        dx, dy = x - xk, y - yk
        t = Ak * math.exp(ak * dx * dx + bk * dx * dy + ck * dy * dy)
        ux, uy = 2 * ak * dx + bk * dy, bk * dx + 2 * ck * dy  # d/dx and d/dy of the exponent
        e += t
        H += t * np.array([[ux * ux + 2 * ak, ux * uy + bk], [ux * uy + bk, uy * uy + 2 * ck]])
    return e, H


def coords_of(url, run_id):
    from hydra_db.store import open_db
    from hydra_db.store.arrays import from_bytes
    from hydra_db.store.models import Minimum, Saddle

    db = open_db(url, write=False)
    try:
        return db.read(lambda s: ({m.id: from_bytes(m.coords) for m in s.query(Minimum).filter_by(run_id=run_id)},
                                  {m.id: from_bytes(m.coords) for m in s.query(Saddle).filter_by(run_id=run_id)}))
    finally:
        db.dispose()


def expected_rate(model: str, x_min, x_saddle, T: float) -> float:
    """The issue's formulas on this file's Hessian: htst (Vineyard), overdamped (Langer/Kramers, gamma = 1)."""
    e_min, h_min = energy_and_hessian(*x_min)
    e_sad, h_sad = energy_and_hessian(*x_saddle)
    lam_min, lam_sad = np.linalg.eigvalsh(h_min), np.linalg.eigvalsh(h_sad)
    assert np.all(lam_min > 0) and lam_sad[0] < 0 < lam_sad[1]
    boltzmann = math.exp(-(e_sad - e_min) / T)
    if model == "htst":
        return math.sqrt(np.prod(lam_min)) / math.sqrt(lam_sad[1]) / (2 * math.pi) * boltzmann
    return abs(lam_sad[0]) / (2 * math.pi) * math.sqrt(np.prod(lam_min) / abs(np.prod(lam_sad))) * boltzmann


@pytest.mark.parametrize("model", ["htst", "overdamped"])
@pytest.mark.parametrize("T", [2.0, 10.0, 40.0])
def test_mueller_brown_rates_match_the_analytic_hessian(mb_db, model, T):
    run_id, minima, saddles = read(mb_db)
    assert len(minima) == 3 and len(saddles) == 2  # the surface's three minima and two saddles
    xm, xs = coords_of(mb_db, run_id)
    order = sorted(minima, key=lambda m: m.energy)
    net = build_network(minima, saddles, T, [order[0].id], [order[1].id], model)
    assert len(net.crossings) == 2
    for sid, i, j, ln_ij, ln_ji in net.crossings:
        mi, mj = int(net.ids[i]), int(net.ids[j])
        for m_from, ln_k in ((mi, ln_ij), (mj, ln_ji)):
            want = expected_rate(model, xm[m_from], xs[sid], T)
            assert math.exp(ln_k) == pytest.approx(want, rel=1e-8), (model, T, sid, m_from)
        # the matrix holds them too (scaled by the fastest rate)
        assert net.rate[i, j] * math.exp(net.ln_rate_scale) == pytest.approx(math.exp(ln_ij), rel=1e-12)


def test_stored_harmonic_data_are_the_analytic_spectrum(mb_db):
    """What the worker stored (through the verification, no extra Hessian): ln_prod_eig over the positive
    modes, the saddle's negative eigenvalue, no zero modes on this surface."""
    run_id, minima, saddles = read(mb_db)
    xm, xs = coords_of(mb_db, run_id)
    for m in minima:
        lam = np.linalg.eigvalsh(energy_and_hessian(*xm[m.id])[1])
        assert m.ln_prod_eig == pytest.approx(float(np.sum(np.log(lam))), rel=1e-10) and m.n_zero == 0
    for s in saddles:
        lam = np.linalg.eigvalsh(energy_and_hessian(*xs[s.id])[1])
        assert s.ln_prod_eig == pytest.approx(math.log(lam[1]), rel=1e-10)
        assert s.unstable_eig == pytest.approx(lam[0], rel=1e-10) and s.n_zero == 0
