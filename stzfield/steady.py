"""Steady sliding states of the homogeneous model (paper Fig. 1).

At steady sliding γ̇pl(μ, χ) = v/h and χ̇ = S(μ, χ, ρ) = 0 (eq. 5). For each χ, μ(χ) is
the unique root of γ̇pl(μ, χ) = v/h (γ̇pl increases with μ); the steady compactivities
are then every root of S(μ(χ), χ) = 0, bracketed on a fine logarithmic grid in χ and
refined by Brent's method, so all branches are returned where there are several.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from .laws import plastic_rate
from .layer import inv_chi_tilde
from .terms import local_rate


def stress_for_rate(gdot, chi, rho, P, mu_max=1e3):
    """μ with γ̇pl(μ, χ, ρ) = γ̇ (NaN if even μ = mu_max cannot drive that rate)."""
    if plastic_rate(mu_max, chi, rho, P)[0] < gdot:
        return math.nan
    return brentq(lambda m: plastic_rate(m, chi, rho, P)[0] - gdot, 0.0, mu_max,
                  xtol=1e-15, rtol=1e-14, maxiter=500)


def steady_states(model, v, rho=0.0, chi_range=(0.02, 20.0), samples=400):
    """All steady (χ_ss, μ_ss) of a homogeneous layer of ``model`` (a
    ``layer.LayerModel``: its parameters, thickness, enabled terms and χ̃) at loading
    rate v [m/s] and uniform vibration intensity ρ [-]."""
    P, gdot = model.P, v / model.h
    ich = inv_chi_tilde(rho, model.C, model.X)

    def residual(chi):
        mu = stress_for_rate(gdot, chi, rho, P)
        return math.nan if math.isnan(mu) else local_rate(mu, chi, rho, ich, P,
                                                           model.effects)[0]

    chis = np.geomspace(*chi_range, samples)
    res = np.array([residual(c) for c in chis])
    out = []
    for a, b, ra, rb in zip(chis[:-1], chis[1:], res[:-1], res[1:]):
        if np.isfinite(ra) and np.isfinite(rb) and ra * rb < 0:
            chi = brentq(residual, a, b, xtol=1e-15, rtol=1e-14)
            out.append((chi, stress_for_rate(gdot, chi, rho, P)))
    return out
