"""Named systems, system files and the paper's 24-disk acceptance facts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import minimize

from hydra_db.errors import HydraInputError
from hydra_db.systems import get_system, system_from_file, system_from_spec


def test_paper24_start_configuration():
    s = get_system("paper24")
    p = s.potential
    assert (p.n_particles, p.dim, p.nfree, p.pinned, p.boundary) == (24, 2, 46, (0,), "periodic")
    np.testing.assert_allclose(p.radii[:12], 0.13360268, atol=1e-8)  # paper: R_L = 0.1336
    np.testing.assert_allclose(p.radii[12:], 0.09543049, atol=1e-8)  # paper: R_S = 0.0954
    # docs/engine.md: the start is not a minimum, max|grad V| = 3.6e-3 there
    assert np.abs(p.gradient(s.start)).max() == pytest.approx(3.6e-3, abs=5e-5)


def test_paper24_minimum_energy_and_hessian():
    """Acceptance: descending the start reaches E = 0.3776258257 (docs/engine.md, measured), with Hessian
    eigenvalues 1.04 .. 261. The .mat file's erg_min_unique is 0.37764051, 1.5e-5 higher: the authors'
    descent stops early (their tolerance), so we test against the converged value."""
    s = get_system("paper24")
    p = s.potential
    res = minimize(p.energy_gradient, s.start, jac=True, method="L-BFGS-B",
                   options=dict(ftol=1e-16, gtol=1e-12, maxiter=20000, maxcor=30))
    assert res.fun == pytest.approx(0.3776258257, abs=1e-9)
    assert res.fun < 0.37764051  # below the authors' erg_min_unique
    assert np.linalg.norm(p.displacement(res.x, s.start)) == pytest.approx(0.22, abs=0.01)
    eig = np.linalg.eigvalsh(p.hessian(res.x))
    assert eig[0] == pytest.approx(1.04, abs=0.01)
    assert eig[-1] == pytest.approx(261, abs=1)


@pytest.mark.parametrize("name, energy", [("paper2d", -0.964351116050918), ("muller-brown", -146.69951720995)])
def test_analytic_starts_are_minima(name, energy):
    # energies: BFGS-converged minima (module constants); Mueller-Brown 1979 quote E_A ~ -146.7
    s = get_system(name)
    assert np.abs(s.potential.gradient(s.start)).max() < 1e-8
    assert np.all(np.linalg.eigvalsh(s.potential.hessian(s.start)) > 0)
    assert s.potential.energy(s.start) == pytest.approx(energy, abs=1e-9)
    assert get_system("muller_brown").potential.kind == "muller_brown"


@pytest.mark.parametrize("boundary", ["periodic", "walls"])
@pytest.mark.parametrize("dim", [2, 3])
def test_random_disks_hit_the_packing_fraction(boundary, dim):
    s = get_system("disks", n=31, phi=0.7, size_ratio=1.4, boundary=boundary, seed=4, dim=dim)
    p = s.potential
    volume = (np.pi * p.radii**2).sum() if dim == 2 else (4 / 3 * np.pi * p.radii**3).sum()
    assert volume / np.prod(p.box) == pytest.approx(0.7)
    assert p.radii.max() / p.radii.min() == pytest.approx(1.4)
    assert (p.radii == p.radii.max()).sum() == 15
    if boundary == "walls":
        pts = s.start.reshape(31, dim)
        assert np.all(pts >= p.radii[:, None]) and np.all(pts <= 1 - p.radii[:, None])
    again = get_system("disks", n=31, phi=0.7, boundary=boundary, seed=4, dim=dim)
    np.testing.assert_array_equal(again.start, s.start)
    other = get_system("disks", n=31, phi=0.7, boundary=boundary, seed=5, dim=dim)
    assert not np.array_equal(other.start, s.start)


def test_unknown_names_and_options():
    with pytest.raises(HydraInputError, match="allowed names.*paper24"):
        get_system("paper25")
    with pytest.raises(HydraInputError, match="bogus"):
        get_system("disks", n=10, phi=0.8, bogus=1)
    with pytest.raises(HydraInputError, match="n"):
        get_system("paper24", n=10)
    with pytest.raises(HydraInputError, match="phi"):
        get_system("disks", n=10, phi=-0.1)
    with pytest.raises(HydraInputError, match="n must"):
        get_system("disks", n=1.5, phi=0.8)
    with pytest.raises(HydraInputError, match="size_ratio"):
        get_system("disks", n=10, phi=0.8, size_ratio=0.5)
    with pytest.raises(HydraInputError, match=r"\['dim'\] for spheres"):  # spheres are 3-D by name
        get_system("spheres", dim=2)
    with pytest.raises(HydraInputError, match="phi"):
        get_system("spheres", phi=0.0)


@pytest.mark.parametrize("make", [
    lambda: get_system("paper24"),
    lambda: get_system("paper2d"),
    lambda: get_system("muller-brown"),
    lambda: get_system("disks", n=20, phi=0.8, alpha=2.5, boundary="walls", seed=2),
    lambda: get_system("disks", n=40, phi=0.5, dim=3),
    lambda: get_system("spheres", n=24, phi=0.68, alpha=2.5, boundary="walls", seed=5, epsilon=0.01),
])
def test_spec_round_trip(make, tmp_path):
    s = make()
    spec = s.spec()
    path = tmp_path / "system.json"
    path.write_text(json.dumps(spec))
    for again in (system_from_spec(spec), system_from_file(path)):
        assert again.name == s.name
        assert again.spec() == spec
        np.testing.assert_array_equal(again.start, s.start)
        assert again.potential.energy(again.start) == s.potential.energy(s.start)


GOOD = {"kind": "soft_disks", "radii": [0.1, 0.1], "box": [1.0, 1.0], "boundary": "periodic", "alpha": 2.0,
        "epsilon": 1.0, "pinned": [0], "positions": [[0.2, 0.2], [0.5, 0.5]]}


@pytest.mark.parametrize("change, word", [
    (dict(kind="lj"), "kind"),
    (dict(radii="big"), "radii"),
    (dict(box=[1.0, "x"]), "box"),
    (dict(boundary="open"), "boundary"),
    (dict(alpha="2"), "alpha"),
    (dict(pinned=0), "pinned"),
    (dict(positions=[[0.2, 0.2]]), "positions"),
    (dict(positions=[[0.2, 0.2], ["a", 0.3]]), "positions"),
    (dict(colour="red"), "colour"),
])
def test_malformed_spec_names_the_key(change, word):
    with pytest.raises(HydraInputError, match=word):
        system_from_spec({**GOOD, **change})


def test_malformed_files(tmp_path):
    for key in ("kind", "radii", "box", "positions"):
        spec = {k: v for k, v in GOOD.items() if k != key}
        with pytest.raises(HydraInputError, match=f"missing key '{key}'"):
            system_from_spec(spec)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(HydraInputError, match="not valid JSON"):
        system_from_file(bad)
    with pytest.raises(HydraInputError, match="does not exist"):
        system_from_file(tmp_path / "missing.json")
    bad.write_text("[1, 2]")
    with pytest.raises(HydraInputError, match="JSON object"):
        system_from_file(bad)
    assert system_from_spec(GOOD).potential.pinned == (0,)
    assert system_from_spec({"kind": "paper2d", "positions": [0.1, 0.2]}).start.tolist() == [0.1, 0.2]
