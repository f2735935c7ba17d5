"""Index verification with rattler zero modes, NaN-free results, unjammed packings, invalid input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hydra_db.engine import Status, climb, descend, descend_from_saddle, hydra_step, verify
from hydra_db.engine.verification import ZERO_MODES
from hydra_db.errors import HydraInputError
from hydra_db.params import HSMParams
from hydra_db.potentials.analytic import MullerBrown, Paper2D
from hydra_db.potentials.softdisks import SoftDisks
from hydra_db.systems import get_system

FAST = HSMParams()


@pytest.fixture(scope="module")
def paper24_min():
    system = get_system("paper24")
    res = descend(system.potential, system.start, FAST)
    assert res.status == Status.CONVERGED
    return system.potential, res.x


def _void(pot, x, radius):
    """A point of the unit periodic box at least R_i + radius from every disk centre (brute-force grid)."""
    centres = x.reshape(-1, 2)
    g = (np.arange(200) + 0.5) / 200
    pts = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    d = pts[:, None, :] - centres[None, :, :]
    d -= np.floor(d + 0.5)
    clear = np.all(np.linalg.norm(d, axis=-1) > pot.radii[None, :] + radius, axis=1)
    assert clear.any()
    return pts[np.flatnonzero(clear)[0]]


@pytest.fixture(scope="module")
def with_rattler(paper24_min):
    """paper24's minimum plus a small disk placed in a void: a rattler, whose 2 DOF are exact zero modes."""
    pot, x = paper24_min
    r = 0.01
    radii = np.append(pot.radii, r)
    big = SoftDisks(radii, pot.box, pinned=[0])
    return big, np.append(x, _void(pot, x, r))


def test_rattler_zero_modes_are_counted_not_signed(with_rattler):
    pot, x = with_rattler
    assert pot.rattler_mask(x)[-1]
    v = verify(pot, x, 0)
    assert v.ok, v.message
    assert v.n_negative == 0
    assert v.n_rattler_dof == 2
    assert v.n_zero == 2  # exactly the rattler's two DOF
    assert v.n_positive == pot.nfree - 2
    assert not verify(pot, x, 1).ok


def test_rattler_at_a_saddle_keeps_index_one(paper24_min, with_rattler):
    pot24, x24 = paper24_min
    c = climb(pot24, x24, FAST, 3)
    assert c.status == Status.CONVERGED
    big, _ = with_rattler
    # a void of the saddle configuration: a rattler with no contact at all (one with 1-2 compressed contacts
    # would contribute a genuine negative tangential mode)
    saddle = np.append(c.saddle, _void(pot24, pot24.wrap(c.saddle), big.radii[-1]))
    assert big.rattler_mask(saddle)[-1] and not np.any(big.contact_pairs(saddle) == big.n_particles - 1)
    v = verify(big, saddle, 1)
    assert v.ok and v.n_negative == 1 and v.n_zero == 2, v.message


def test_descend_reports_unjammed_packing():
    system = get_system("disks", n=16, phi=0.3, seed=1)
    res = descend(system.potential, system.start, FAST)
    assert res.status == Status.UNJAMMED, res.message
    assert "unjammed" in res.message
    assert res.energy < 1e-14 and res.verification.n_zero > 0
    assert not res.success


def _walk(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _walk(v)
    elif isinstance(value, list):
        for v in value:
            yield from _walk(v)
    else:
        yield value


def _assert_no_nan(result):
    d = result.to_dict()
    json.dumps(d)  # JSON-able
    for v in _walk(d):
        assert not (isinstance(v, float) and math.isnan(v))
    for name in ("saddle", "path", "path_energies", "minimum", "x", "unstable_mode"):
        arr = getattr(result, name, None)
        if arr is not None:
            assert not np.any(np.isnan(arr)), name


def test_results_have_no_nan_success_and_failure():
    mb = MullerBrown()
    params = HSMParams(extend="random", dist_ext=0.1, dt=2e-5)
    x_min = descend(mb, (-0.558, 1.442), params).x
    statuses = set()
    for seed in range(6):  # some MB strings run away to infinity, others reach S1
        for method in ("fast", "paper"):
            c = climb(mb, x_min, params.replace(method=method, n_step_max=20_000), seed)
            statuses.add(c.status)
            _assert_no_nan(c)
    assert Status.RUNAWAY in statuses and Status.CONVERGED in statuses
    ok = climb(mb, x_min, params, 0)
    _assert_no_nan(descend_from_saddle(mb, ok.saddle, x_min, params))
    _assert_no_nan(hydra_step(mb, x_min, params.replace(n_strings=3), seed=0, processes=1))


def test_invalid_inputs_raise_naming_the_parameter():
    pot = Paper2D()
    x = np.array([-0.4149, 0.8242])
    with pytest.raises(HydraInputError, match="n_images"):
        HSMParams(n_images=2)
    with pytest.raises(HydraInputError, match="dt"):
        HSMParams(dt=0.0)
    with pytest.raises(HydraInputError, match="nu"):
        HSMParams(nu=1.0)
    with pytest.raises(HydraInputError, match="x_min"):
        climb(pot, [0.0, 0.0, 0.0], FAST, 0)
    with pytest.raises(HydraInputError, match="x_min"):
        climb(pot, [np.nan, 0.0], FAST, 0)
    with pytest.raises(HydraInputError, match="x0"):
        descend(pot, [np.inf, 0.0], FAST)
    with pytest.raises(HydraInputError, match="seed"):
        climb(pot, x, FAST, -1)
    with pytest.raises(HydraInputError, match="saddle"):
        descend_from_saddle(pot, [1.0], x, FAST)
    with pytest.raises(HydraInputError, match="processes"):
        hydra_step(pot, x, FAST, 0, processes=0)


def test_unexplained_zero_mode_is_a_status_not_converged():
    """Paper2D's Hessian is diag(2 - pi^2 sin(pi x), 2 - pi^2 cos(pi y)): at sin(pi x) = 2/pi^2 one eigenvalue
    is zero up to rounding, a flat direction that no rattler or translation explains."""
    x = np.array([math.asin(2.0 / math.pi**2) / math.pi, 0.8])
    v = verify(Paper2D(), x, 0)
    assert v.status == ZERO_MODES and not v.ok
    assert v.n_negative == 0 and v.n_zero == 1
    assert "1 zero modes, expected 0 (0 rattler DOF removed)" in v.message
    assert verify(Paper2D(), x - np.array([0.05, 0.0]), 0).ok  # off the flat point: positive curvature


def test_pinned_rattler_is_reported_and_translations_counted(paper24_min, with_rattler):
    """Pin only the rattler: it holds nothing, so the backbone keeps its 2 rigid translations. Those are the
    zero modes expected (reported as such, with the pinned rattler named), not an unexplained 'index 0' with 2
    zero modes; pinning a backbone particle as well removes them."""
    big, x = with_rattler
    r = big.n_particles - 1
    only_rattler = SoftDisks(big.radii, big.box, pinned=[r])
    v = verify(only_rattler, x, 0)
    assert v.ok and v.n_negative == 0 and v.n_zero == 2 and v.n_rattler_dof == 0, v.message
    assert f"pinned particle(s) [{r}] are rattlers and hold nothing" in v.message
    assert "2 rigid translations" in v.message
    both = verify(SoftDisks(big.radii, big.box, pinned=[0, r]), x, 0)
    assert both.ok and both.n_zero == 0 and "rigid translations" not in both.message
    assert "pinned particle(s) [%d]" % r in both.message


@pytest.mark.parametrize("energy, length", [(1e-12, 1.0), (1e6, 1.0), (1.0, 0.01), (1.0, 100.0)])
def test_verification_is_scale_free(paper24_min, energy, length):
    """V -> energy * V(x / length) scales the Hessian by energy / length^2: the same index and zero modes, the
    zero threshold scaled alike, ln prod(lambda) shifted by n_positive * ln(energy / length^2). (The old floor
    max(1, |lambda|max) made every mode 'zero' at epsilon = 1e-12.)"""
    pot, x = paper24_min
    ref = verify(pot, x, 0)
    scaled = SoftDisks(pot.radii * length, pot.box * length, alpha=pot.alpha, epsilon=pot.epsilon * energy,
                       pinned=list(pot.pinned))
    v = verify(scaled, x * length, 0)
    factor = energy / length**2
    assert v.ok, v.message
    assert (v.n_negative, v.n_zero, v.n_positive) == (ref.n_negative, ref.n_zero, ref.n_positive)
    assert v.zero_tol == pytest.approx(ref.zero_tol * factor, rel=1e-9)
    assert v.ln_prod_eig == pytest.approx(ref.ln_prod_eig + ref.n_positive * math.log(factor), rel=1e-9)
    np.testing.assert_allclose(v.eigenvalues, ref.eigenvalues * factor, rtol=1e-8)


@pytest.mark.parametrize("sparse", [False, True])
def test_a_particle_squeezed_between_collinear_contacts_keeps_its_negative_modes(sparse):
    """Three equal disks (sigma = 0.2) in a row in a periodic box 0.54 long: every pair overlaps (r = 0.18), each
    disk has two collinear contacts, so every one is a rattler by count, yet the straight chain is a stationary
    point of index 2. Analytic spectrum, V = (1 - r/sigma)^2: across the contacts V'(r)/r = -1/0.18 times the
    ring Laplacian's (0, 3, 3), along them V'' = 2/sigma^2 = 50 times the same, so -50/3 (twice), 0 (the two
    translations) and 150 (twice). Removing the rattlers' DOF used to hide both negative modes."""
    pot = SoftDisks([0.1] * 3, [0.54, 1.0], pinned=[])
    x = np.array([0.09, 0.5, 0.27, 0.5, 0.45, 0.5])
    assert pot.rattler_mask(x).all()
    v = verify(pot, x, 2, sparse=sparse)
    assert v.status == Status.CONVERGED, v.message
    assert v.n_negative == 2 and v.n_zero == 2
    lam = np.sort(v.eigenvalues)
    np.testing.assert_allclose(lam[:2], [-50.0 / 3.0] * 2, rtol=1e-12)
    assert verify(pot, x, 0, sparse=sparse).status == Status.NOT_MINIMUM


def test_a_saddle_whose_unstable_mode_is_an_under_coordinated_particle_has_index_one():
    """disks N = 64, phi = 0.86 (system seed 0), string string_seed(1, 7): the climb ends where particle 56, held
    by two collinear contacts, is squeezed through the gap between them (docs/engine.md). The full free-DOF
    Hessian there has exactly one negative eigenvalue; verification counted 0 when it removed every rattler
    DOF, and the saddle was rejected as index_not_one."""
    from hydra_db.engine.hydra import string_seed

    system = get_system("disks", n=64, phi=0.86, seed=0)
    pot = system.potential
    params = HSMParams.for_system(pot, method="fast")
    x_min = descend(pot, system.start, params).x
    c = climb(pot, x_min, params, string_seed(1, 7))
    assert c.status == Status.CONVERGED, c.message
    lam = np.linalg.eigvalsh(pot.hessian(c.saddle))
    assert np.count_nonzero(lam < -1e-9 * np.abs(lam).max()) == 1
    gates = [i for i in np.flatnonzero(pot.rattler_mask(c.saddle))]
    assert 56 in gates and "under-coordinated particle(s) [56] kept" in c.message
