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

from .laws import chi_rate, plastic_rate_array

from . import _cache

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)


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


def jacobian_pattern(n):
    """(rows, cols) of the Jacobian's nonzeros, in the order of ``jacobian_values``."""
    rows = np.r_[np.arange(n), np.arange(n - 1), np.arange(1, n), np.arange(n),
                 np.full(n + 1, n), np.full(n + 1, n + 1)]
    cols = np.r_[np.arange(n), np.arange(1, n), np.arange(n - 1), np.full(n, n),
                 np.arange(n + 1), np.arange(n + 1)]
    return rows, cols


def jacobian_values(dl, dd, du, bcol, crow, dmu, h_over_Gp):
    """Nonzeros of the Jacobian from the pieces of ``layer_jacobian`` (slip row = -(h p/G)
    times the μ row)."""
    return np.r_[dd, du[:-1], dl[:-1], bcol, crow, dmu, -h_over_Gp * crow, -h_over_Gp * dmu]


def layer_jacobian_dense(y, *args):
    """Dense (N+2)×(N+2) Jacobian assembled from ``layer_jacobian`` (tests)."""
    n = y.size - 2
    f = np.empty_like(y)
    gpl = np.empty(n)
    dl, dd, du, bcol, crow = (np.zeros(n) for _ in range(5))
    dmu = layer_jacobian(y, *args, f, gpl, dl, dd, du, bcol, crow)
    h, G_p = args[-1], args[-3]
    J = np.zeros((n + 2, n + 2))
    J[jacobian_pattern(n)] = jacobian_values(dl, dd, du, bcol, crow, dmu, h / G_p)
    return J


class LayerModel:
    """The discretised layer bound to one scene's parameters.

    Args:
        P: packed material parameters (``laws.pack_params``)
        n: number of cells; h: thickness [m]; v: loading rate [m/s]; G_p: G/p [-]
        rho: vibration intensity per cell [-]; inv_chi_tilde: 1/χ̃(ρ) per cell [-]
        friction, vibration: effect switches; D0 [m²/s], ell [m]: diffusivity D0 + ℓ²|γ̇pl|
        forcing: optional t ↦ (ρ(z, t), 1/χ̃(ρ)) for time-dependent vibration (``set_time``)
    """

    def __init__(self, P, n, h, v, G_p, rho, inv_chi_tilde, friction, vibration, D0=0.0, ell=0.0,
                 forcing=None):
        self.P = np.asarray(P, dtype=np.float64)
        self.n, self.h, self.v, self.G_p = int(n), float(h), float(v), float(G_p)
        self.rho = np.array(np.broadcast_to(rho, (n,)), dtype=np.float64)
        self.ichit = np.array(np.broadcast_to(inv_chi_tilde, (n,)), dtype=np.float64)
        self.friction, self.vibration = bool(friction), bool(vibration)
        self.D0, self.ell2 = float(D0), float(ell) ** 2
        self.forcing = forcing
        self.gpl = np.empty(n)
        self.jac_pieces = tuple(np.zeros(n) for _ in range(5))  # dl, dd, du, bcol, crow

    def set_time(self, t):
        """Update ρ(z) and 1/χ̃ in place to time t (no-op without time-dependent forcing)."""
        if self.forcing is not None:
            rho, ichit = self.forcing(t)
            np.copyto(self.rho, rho)
            np.copyto(self.ichit, ichit)

    @property
    def args(self):
        return (self.rho, self.ichit, self.P, self.friction, self.vibration,
                self.D0, self.ell2, self.G_p, self.v, self.h)

    def rhs(self, y, out=None):
        """dy/dt for y = [χ_0..χ_{N-1}, μ, s]."""
        out = np.empty_like(y) if out is None else out
        return layer_rhs(y, *self.args, out, self.gpl)

    def jacobian(self, y, f):
        """Fill f = dy/dt and the Jacobian pieces; returns (dl, dd, du, bcol, crow, ∂μ̇/∂μ)."""
        dmu = layer_jacobian(y, *self.args, f, self.gpl, *self.jac_pieces)
        return (*self.jac_pieces, dmu)

    def jacobian_values(self, y, f):
        """Nonzeros of the Jacobian at y (order of ``jacobian_pattern``); fills f = dy/dt."""
        return jacobian_values(*self.jacobian(y, f), self.h / self.G_p)

    def atol_vector(self, atol):
        """Absolute tolerance per component: atol on χ and μ, atol·h [m] on the slip."""
        vec = np.full(self.n + 2, float(atol))
        vec[self.n + 1] = atol * self.h
        return vec

    def plastic_rate(self, y):
        """γ̇pl(z) [1/s] of state y (a new array)."""
        return plastic_rate_array(y[self.n], y[: self.n], self.rho, self.P, np.empty(self.n))


_cache.end()
