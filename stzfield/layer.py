"""The layer discretised across its thickness: right side and analytic Jacobian.

State vector y = [χ_0 … χ_{N-1}, μ, s] (N cell averages of χ on a uniform grid of
width Δz = h/N, the stress ratio μ shared by the layer, the slip s [m]):

    χ̇_i = S(μ, χ_i, ρ_i) + (F_{i+1/2} - F_{i-1/2}) / Δz,
    F_{i+1/2} = D_{i+1/2} (χ_{i+1} - χ_i) / Δz,  D_{i+1/2} = (D_i + D_{i+1})/2,
    D_i = D0 + ℓ² |γ̇pl_i|,  F_{-1/2} = F_{N-1/2} = 0 (no flux at the walls),
    μ̇ = (G/p) (v/h - ⟨γ̇pl⟩),   ṡ = h ⟨γ̇pl⟩       (MODEL.md §2, eq. 3)

S is eq. (5) (``laws.chi_rate``). The finite-volume form conserves Σχ_i exactly under
diffusion alone. The Jacobian is a tridiagonal χ block bordered by the μ column and
the μ and s rows; ``linalg`` solves it in O(N).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .laws import chi_rate


@nb.njit(cache=True)
def layer_rhs(y, rho, ichit, P, friction, vibration, D0, ell2, G_p, v, h, f, gpl):
    """f = dy/dt for y = [χ, μ, s]; also fills gpl with γ̇pl(z) [1/s]."""
    n = y.size - 2
    mu = y[n]
    inv_dz2 = (n / h) ** 2
    diffusion = D0 > 0.0 or ell2 > 0.0
    total = 0.0
    for i in range(n):
        r = chi_rate(mu, y[i], rho[i], ichit[i], P, friction, vibration)
        f[i] = r[0]
        gpl[i] = r[3]
        total += r[3]
    if diffusion:
        for i in range(n - 1):
            Dh = D0 + 0.5 * ell2 * (abs(gpl[i]) + abs(gpl[i + 1]))
            flux = Dh * (y[i + 1] - y[i]) * inv_dz2
            f[i] += flux
            f[i + 1] -= flux
    mean = total / n
    f[n] = G_p * (v / h - mean)
    f[n + 1] = h * mean
    return f


@nb.njit(cache=True)
def layer_jacobian(y, rho, ichit, P, friction, vibration, D0, ell2, G_p, v, h,
                   f, gpl, dl, dd, du, bcol, crow):
    """Right side f and the Jacobian of the χ, μ rows (see module docstring).

    dl, dd, du: sub-, main and super-diagonal of ∂χ̇/∂χ; bcol = ∂χ̇/∂μ;
    crow = ∂μ̇/∂χ. Returns ∂μ̇/∂μ. The slip row is -(h p/G) times the μ row.
    """
    n = y.size - 2
    mu = y[n]
    inv_dz2 = (n / h) ** 2
    diffusion = D0 > 0.0 or ell2 > 0.0
    total = 0.0
    dmu_sum = 0.0
    for i in range(n):
        S, dS_mu, dS_chi, g, dg_mu, dg_chi = chi_rate(
            mu, y[i], rho[i], ichit[i], P, friction, vibration
        )
        f[i] = S
        gpl[i] = g
        dd[i] = dS_chi
        bcol[i] = dS_mu
        crow[i] = -G_p * dg_chi / n
        total += g
        dmu_sum += dg_mu
        # park ∂|γ̇|/∂χ and ∂|γ̇|/∂μ for the diffusion terms
        if diffusion:
            sg = 1.0 if g >= 0.0 else -1.0
            du[i] = sg * dg_chi
            dl[i] = sg * dg_mu
    if diffusion:
        # dl[i], du[i] hold ∂|γ̇_i|/∂μ, ∂|γ̇_i|/∂χ_i until interface i overwrites them
        for i in range(n - 1):
            Dh = D0 + 0.5 * ell2 * (abs(gpl[i]) + abs(gpl[i + 1]))
            grad = (y[i + 1] - y[i]) * inv_dz2
            dF_dchi_i = -Dh * inv_dz2 + 0.5 * ell2 * du[i] * grad
            dF_dchi_j = Dh * inv_dz2 + 0.5 * ell2 * du[i + 1] * grad
            dF_dmu = 0.5 * ell2 * (dl[i] + dl[i + 1]) * grad
            f[i] += Dh * grad
            f[i + 1] -= Dh * grad
            dd[i] += dF_dchi_i
            dd[i + 1] -= dF_dchi_j
            bcol[i] += dF_dmu
            bcol[i + 1] -= dF_dmu
            du[i] = dF_dchi_j
            dl[i] = -dF_dchi_i
    else:
        dl[:] = 0.0
        du[:] = 0.0
    dl[n - 1] = 0.0
    du[n - 1] = 0.0
    mean = total / n
    f[n] = G_p * (v / h - mean)
    f[n + 1] = h * mean
    return -G_p * dmu_sum / n


def layer_jacobian_dense(y, *args):
    """Dense (N+2)×(N+2) Jacobian assembled from ``layer_jacobian`` (tests, scipy)."""
    n = y.size - 2
    f = np.empty_like(y)
    gpl = np.empty(n)
    dl, dd, du, bcol, crow = (np.zeros(n) for _ in range(5))
    dmu = layer_jacobian(y, *args, f, gpl, dl, dd, du, bcol, crow)
    J = np.zeros((n + 2, n + 2))
    idx = np.arange(n)
    J[idx, idx] = dd
    J[idx[:-1], idx[:-1] + 1] = du[:-1]
    J[idx[:-1] + 1, idx[:-1]] = dl[:-1]
    J[:n, n] = bcol
    J[n, :n] = crow
    J[n, n] = dmu
    h, G_p = args[-1], args[-3]
    J[n + 1, : n + 1] = -(h / G_p) * J[n, : n + 1]
    return J
