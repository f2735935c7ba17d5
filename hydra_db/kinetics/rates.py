"""Harmonic rate constants of one saddle crossing, and harmonic populations of minima.

Units: k_B = 1, unit masses, energies and the temperature T in units of epsilon; lengths in the system's
units, so time is in units of sqrt(m sigma^2 / epsilon) (htst) or gamma sigma^2 / epsilon with gamma = 1
(overdamped).

Both models take the harmonic data the verification stores (hydra_db.engine.verification):
``ln_prod_eig`` = sum of ln(lambda) over the positive non-zero eigenvalues of the free-DOF Hessian (at a
saddle without its unstable mode) and ``unstable_eig`` = the saddle's negative eigenvalue lambda_u.

* ``htst`` -- harmonic transition-state theory for inertial dynamics (Vineyard, J. Phys. Chem. Solids 3,
  121 (1957); the form PATHSAMPLE uses, Wales, Mol. Phys. 100, 3285 (2002)):

      k = (1 / 2 pi) * prod_i nu_i(min) / prod_i' nu_i'(saddle) * exp(-(E_saddle - E_min) / T)
        = (1 / 2 pi) * exp((ln_prod_eig(min) - ln_prod_eig(saddle)) / 2) * exp(-dE / T),

  with angular frequencies nu = sqrt(lambda) (unit masses).
* ``overdamped`` -- Langer's multidimensional Kramers rate in the Smoluchowski (high-friction) limit with
  friction gamma = 1 (Langer, Ann. Phys. 54, 258 (1969); Haenggi, Talkner & Borkovec, Rev. Mod. Phys. 62,
  251 (1990), Sec. IV, the Smoluchowski limit gamma -> infinity):

      k = (|lambda_u| / 2 pi gamma) * sqrt(det H_min / |det H_saddle|) * exp(-dE / T)
        = htst rate * sqrt(|lambda_u|),

  since |det H_saddle| = |lambda_u| exp(ln_prod_eig(saddle)).

Harmonic (configurational) population of minimum i, up to a factor common to minima with the same number of
vibrational modes: p_i ~ exp(-E_i / T - ln_prod_eig_i / 2) (the momentum integrals and the (2 pi T)^(n/2) of
the Gaussian integral are common). With these populations and either model, p_i k_ij = p_j k_ji for every
saddle exactly (both sides equal exp(-E_saddle / T - ln_prod_eig(saddle) / 2) / 2 pi, times sqrt|lambda_u|):
detailed balance holds by construction, to rounding. Where a minimum and its saddle have different numbers
of zero modes (a rattler caged in one and not the other) the two products run over different numbers of
modes and the prefactor has units; such a rate is computed as above and flagged (``dimension_mismatch``).
"""

from __future__ import annotations

import math

MODELS = ("htst", "overdamped")
LN_TWO_PI = math.log(2.0 * math.pi)


def ln_rate(model: str, e_min: float, lnp_min: float, e_saddle: float, lnp_saddle: float,
            unstable_eig: float | None, temperature: float) -> float:
    """ln k of the crossing from a minimum over a saddle (module docstring); ``unstable_eig`` is needed by
    ``overdamped`` only."""
    ln_k = (lnp_min - lnp_saddle) / 2.0 - (e_saddle - e_min) / temperature - LN_TWO_PI
    if model == "htst":
        return ln_k
    if model == "overdamped":
        if unstable_eig is None or not unstable_eig < 0.0:
            raise ValueError(f"overdamped rate needs the saddle's negative eigenvalue, got {unstable_eig!r}")
        return ln_k + 0.5 * math.log(-unstable_eig)
    raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")


def ln_population(energy: float, lnp: float, temperature: float) -> float:
    """ln of the unnormalised harmonic population of a minimum (module docstring)."""
    return -energy / temperature - lnp / 2.0
