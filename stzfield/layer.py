"""The layer discretised across its thickness: right side and analytic Jacobian.

State vector y = [χ_0 … χ_{N-1}, μ, s] (``layout``: N cell averages of χ on cells of
width Δz_i (h/N on a uniform grid), the stress ratio μ shared by the layer, the slip s [m]):

    χ̇_i = S(μ, χ_i, ρ_i(t)) + (F_{i+1/2} - F_{i-1/2}) / Δz_i,
    F_{i+1/2} = D_{i+1/2} (χ_{i+1} - χ_i) / (z_{i+1} - z_i),  D_{i+1/2} = (D_i + D_{i+1})/2,
    D_i = D0 + ℓ² |γ̇pl_i|,  F_{-1/2} = F_{N-1/2} = 0 (no flux at the walls),
    μ̇ = (G/p) (v/h - ⟨γ̇pl⟩) [- μ ṗ/p],   ṡ = h ⟨γ̇pl⟩,  ⟨γ̇pl⟩ = Σ γ̇pl_i Δz_i / h   (eq. 3)

S is the sum of the enabled terms of eq. (5) (``terms.local_rate``; for a layer of 16 cells
or more the staged ``terms.local_rates``, the same bits). The finite-volume
form conserves Σ χ_i Δz_i exactly under diffusion alone. The kernels take the uniform
factors (N/h)² and 1/N and multiply by the grid factors ``geo`` (``layout``), which are
exactly 1 on a uniform grid, so uniform results do not depend on them. The Jacobian is a tridiagonal χ block
bordered by the μ column and the μ and s rows; ``linalg`` solves it in O(N).

Everything a kernel needs travels in five arrays: ``P`` the material parameters
(``laws.pack_params``), ``C`` the layer's scalars (indices ``C_*``: G/p, v, h, D0, ℓ²,
effect flags, and the forcing of the current time segment), ``prof`` the vibration
profile ρ_w f(z_i), ``X`` the χ̃(ρ) table and ``geo`` the cell geometry. Within a segment the forcing is
g(t) = g0 + g1 (t - t_ref), so ρ_i(t) = prof_i g(t): the kernels take the time t and the
integrators see a non-autonomous right side only where g1 ≠ 0 (ramps). A ramp of the
normal stress p(t) = p0 + p1 (t - t_ref) (``loading``) is the one case where the kernels
change their inputs: each call first sets τ = a√(ρ_g/p(t)) in P and kh/p(t) in C
(``pressure_at``), a function of t alone, so the order of calls does not matter; the
μ row gains -μ ṗ/p (σ = μp obeys σ̇ = k(v - h⟨γ̇pl⟩)).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from . import _cache
from .laws import I_TAU, plastic_rate
from .layout import Layout
from .terms import (DIFFUSION, STAGED_MIN, VIBRATION, local_rate,  # noqa: F401  (DIFFUSION: pde)
                    local_rates)

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

(C_GP, C_V, C_H, C_D0, C_ELL2, C_FLAGS, C_TREF, C_G0, C_G1, C_ICHIT, C_TABLE, C_VREF, C_V1,
 C_VA, C_VW, C_PREF, C_P0, C_P1, C_KH, C_A, C_RHOG, C_PDOT) = range(22)
C_SIZE = 22


@nb.njit(cache=True, inline="always")
def pressure_at(t, P, C):
    """On a ramp of p (C[C_P1] ≠ 0): set τ(p(t)) in P, kh/p(t) in C[C_GP] and ṗ/p in
    C[C_PDOT]; nothing otherwise."""
    if C[C_P1] != 0.0:
        p = C[C_P0] + C[C_P1] * (t - C[C_PREF])
        P[I_TAU] = C[C_A] * math.sqrt(C[C_RHOG] / p)
        C[C_GP] = C[C_KH] / p
        C[C_PDOT] = C[C_P1] / p


@nb.njit(cache=True, inline="always")
def load_point_velocity(t, C):
    """v(t) [m/s] = v0 + v1 (t - t_ref) + A sin(ω t) in the current segment (``loading``);
    exactly C[C_V] for constant loading."""
    v = C[C_V]
    if C[C_V1] != 0.0:
        v += C[C_V1] * (t - C[C_VREF])
    if C[C_VA] != 0.0:
        v += C[C_VA] * math.sin(C[C_VW] * t)
    return v


@nb.njit(cache=True)
def inv_chi_tilde(rho, C, X):
    """1/χ̃(ρ): the constant C[C_ICHIT], or the monotone cubic (PCHIP) table in ln ρ held
    in X = [m, x_0 … x_m, c_0k, c_1k, c_2k, c_3k for k < m] (constant beyond its ends)."""
    if C[C_TABLE] == 0.0 or rho <= 0.0:
        return C[C_ICHIT]
    m = int(X[0])
    x = math.log(rho)
    if x <= X[1]:
        x, k = X[1], 0
    elif x >= X[m + 1]:
        x, k = X[m + 1], m - 1
    else:
        lo, hi = 0, m
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if X[1 + mid] <= x:
                lo = mid
            else:
                hi = mid
        k = lo
    d = x - X[1 + k]
    base = m + 2 + 4 * k
    chi = ((X[base] * d + X[base + 1]) * d + X[base + 2]) * d + X[base + 3]
    return 1.0 / chi


@nb.njit(cache=True, inline="always")
def _rates(mu, y, n, prof, g, P, C, X, effects):
    """``terms.local_rates`` of the n cells of y at ρ_i = prof_i g, in rows 0-5 of a new
    (8, n) array (rows 6, 7: ρ_i and 1/χ̃(ρ_i))."""
    r = np.empty((8, n))
    rho, icht = r[6], r[7]
    vib = effects & VIBRATION
    for i in range(n):
        rho[i] = prof[i] * g
        icht[i] = inv_chi_tilde(rho[i], C, X) if vib else 0.0
    return local_rates(mu, y[:n], rho, icht, P, effects, r)


@nb.njit(cache=True)
def layer_rhs(t, y, P, C, prof, X, geo, f, gpl):
    """f = dy/dt at time t for y = [χ, μ, s]; also fills gpl with γ̇pl(z) [1/s]."""
    n = y.size - 2
    mu = y[n]
    h = C[C_H]
    pressure_at(t, P, C)
    inv_dz2 = (n / h) ** 2
    effects = int(C[C_FLAGS])
    g = C[C_G0] + C[C_G1] * (t - C[C_TREF])
    total = 0.0
    if n >= STAGED_MIN:
        r = _rates(mu, y, n, prof, g, P, C, X, effects)
        for i in range(n):
            f[i] = r[0, i]
            gpl[i] = r[3, i]
            total += r[3, i] * geo[0, i]
    else:
        for i in range(n):
            rho = prof[i] * g
            r1 = local_rate(mu, y[i], rho, inv_chi_tilde(rho, C, X) if effects & VIBRATION
                            else 0.0, P, effects)
            f[i] = r1[0]
            gpl[i] = r1[3]
            total += r1[3] * geo[0, i]
    if effects & DIFFUSION:
        D0, ell2 = C[C_D0], C[C_ELL2]
        for i in range(n - 1):
            Dh = D0 + 0.5 * ell2 * (abs(gpl[i]) + abs(gpl[i + 1]))
            flux = Dh * (y[i + 1] - y[i]) * inv_dz2
            f[i] += flux * geo[1, i]
            f[i + 1] -= flux * geo[2, i]
    mean = total / n
    f[n] = C[C_GP] * (load_point_velocity(t, C) / h - mean)
    if C[C_P1] != 0.0:
        f[n] -= mu * C[C_PDOT]
    f[n + 1] = h * mean
    return f


@nb.njit(cache=True)
def layer_jacobian(t, y, P, C, prof, X, geo, f, gpl, J):
    """Right side f and the Jacobian of the χ, μ rows at time t (module docstring).

    J rows: 0 dl, 1 dd, 2 du (sub-, main and super-diagonal of ∂χ̇/∂χ), 3 bcol = ∂χ̇/∂μ,
    4 crow = ∂μ̇/∂χ. Returns ∂μ̇/∂μ. The slip row is -(h p/G) times the μ row without
    its -μṗ/p term (``slip_row``).
    """
    n = y.size - 2
    mu = y[n]
    pressure_at(t, P, C)
    h, G_p = C[C_H], C[C_GP]
    inv_dz2 = (n / h) ** 2
    effects = int(C[C_FLAGS])
    diffusion = effects & DIFFUSION
    g_t = C[C_G0] + C[C_G1] * (t - C[C_TREF])
    dl, dd, du, bcol, crow = J[0], J[1], J[2], J[3], J[4]
    total = 0.0
    dmu_sum = 0.0
    staged = n >= STAGED_MIN
    r = _rates(mu, y, n, prof, g_t, P, C, X, effects) if staged else J[:1, :0]
    for i in range(n):
        if staged:
            S, dS_mu, dS_chi = r[0, i], r[1, i], r[2, i]
            g, dg_mu, dg_chi = r[3, i], r[4, i], r[5, i]
        else:
            rho = prof[i] * g_t
            S, dS_mu, dS_chi, g, dg_mu, dg_chi = local_rate(
                mu, y[i], rho, inv_chi_tilde(rho, C, X) if effects & VIBRATION else 0.0, P,
                effects)
        f[i] = S
        gpl[i] = g
        dd[i] = dS_chi
        bcol[i] = dS_mu
        crow[i] = -G_p * dg_chi * geo[0, i] / n
        total += g * geo[0, i]
        dmu_sum += dg_mu * geo[0, i]
        if diffusion:  # park ∂|γ̇|/∂χ and ∂|γ̇|/∂μ for the diffusion terms
            sg = 1.0 if g >= 0.0 else -1.0
            du[i] = sg * dg_chi
            dl[i] = sg * dg_mu
    if diffusion:
        D0, ell2 = C[C_D0], C[C_ELL2]
        # dl[i], du[i] hold ∂|γ̇_i|/∂μ, ∂|γ̇_i|/∂χ_i until interface i overwrites them
        for i in range(n - 1):
            Dh = D0 + 0.5 * ell2 * (abs(gpl[i]) + abs(gpl[i + 1]))
            grad = (y[i + 1] - y[i]) * inv_dz2
            dF_dchi_i = -Dh * inv_dz2 + 0.5 * ell2 * du[i] * grad
            dF_dchi_j = Dh * inv_dz2 + 0.5 * ell2 * du[i + 1] * grad
            dF_dmu = 0.5 * ell2 * (dl[i] + dl[i + 1]) * grad
            a, b = geo[1, i], geo[2, i]
            f[i] += Dh * grad * a
            f[i + 1] -= Dh * grad * b
            dd[i] += dF_dchi_i * a
            dd[i + 1] -= dF_dchi_j * b
            bcol[i] += dF_dmu * a
            bcol[i + 1] -= dF_dmu * b
            du[i] = dF_dchi_j * a
            dl[i] = -dF_dchi_i * b
    else:
        for i in range(n):
            dl[i] = 0.0
            du[i] = 0.0
    dl[n - 1] = 0.0
    du[n - 1] = 0.0
    mean = total / n
    f[n] = G_p * (load_point_velocity(t, C) / h - mean)
    f[n + 1] = h * mean
    if C[C_P1] != 0.0:
        f[n] -= mu * C[C_PDOT]
        return -G_p * dmu_sum / n - C[C_PDOT]
    return -G_p * dmu_sum / n


@nb.njit(cache=True)
def plastic_rate_array(mu, chi, rho, P, out):
    """γ̇pl(z) [1/s] for a whole profile χ(z), ρ(z) at one μ."""
    for i in range(chi.size):
        out[i] = plastic_rate(mu, chi[i], rho[i], P)[0]
    return out


def jacobian_pattern(n):
    """(rows, cols) of the Jacobian's nonzeros, in the order of ``jacobian_values``."""
    rows = np.r_[np.arange(n), np.arange(n - 1), np.arange(1, n), np.arange(n),
                 np.full(n + 1, n), np.full(n + 1, n + 1)]
    cols = np.r_[np.arange(n), np.arange(1, n), np.arange(n - 1), np.full(n, n),
                 np.arange(n + 1), np.arange(n + 1)]
    return rows, cols


def jacobian_values(J, j_mu, h_over_Gp, pdot=0.0):
    """Nonzeros of the Jacobian from the pieces of ``layer_jacobian`` (slip row = -(h p/G)
    times the μ row without its -ṗ/p, ``pdot`` = C[C_PDOT])."""
    dl, dd, du, bcol, crow = J
    return np.r_[dd, du[:-1], dl[:-1], bcol, crow, j_mu, -h_over_Gp * crow,
                 -h_over_Gp * (j_mu + pdot)]


def pchip_table(rho, chi_tilde) -> np.ndarray:
    """The X array of ``inv_chi_tilde`` for a [ρ, χ̃] table (PCHIP in ln ρ)."""
    from scipy.interpolate import PchipInterpolator

    x = np.log(np.asarray(rho, dtype=float))
    c = PchipInterpolator(x, np.asarray(chi_tilde, dtype=float)).c  # (4, m), highest power first
    m = x.size - 1
    return np.r_[float(m), x, c.T.ravel()]


class LayerModel:
    """The discretised layer bound to one scene's parameters (built by ``runner.build_model``).

    Args:
        P: packed material parameters (``laws.pack_params``)
        n: number of cells; h: thickness [m]; v: loading rate [m/s]; G_p: G/p [-]
        effects: ``terms`` flags; D0 [m²/s], ell [m]: diffusivity D0 + ℓ²|γ̇pl|
        profile: ρ_w f(z_i) per cell [-]; chi_tilde: constant χ̃, or a [[ρ, χ̃], ...] table
        layout: the cells (``layout.Layout``; default N uniform cells on [0, h])
    """

    def __init__(self, P, n, h, v, G_p, effects, D0=0.0, ell=0.0, profile=None,
                 chi_tilde=0.25, layout=None):
        self.P = np.asarray(P, dtype=np.float64)
        self.layout = layout or Layout(n, h)
        self.n, self.h, self.v = self.layout.n, self.layout.h, float(v)
        self.effects = int(effects)
        self.D0, self.ell2 = float(D0), float(ell) ** 2
        self.C = np.zeros(C_SIZE)
        self.C[[C_GP, C_V, C_H, C_D0, C_ELL2, C_FLAGS]] = (
            float(G_p), self.v, self.h, float(D0), float(ell) ** 2, float(self.effects))
        self.prof = np.zeros(n) if profile is None else np.array(profile, dtype=np.float64)
        if isinstance(chi_tilde, (int, float)):
            self.C[C_ICHIT] = 1.0 / chi_tilde
            self.X = np.zeros(1)
            self.inv_chi_tilde_numpy = lambda rho: np.full(np.shape(rho), 1.0 / chi_tilde)
        else:
            tab = np.asarray(chi_tilde, dtype=float)
            self.C[C_TABLE] = 1.0
            self.X = pchip_table(tab[:, 0], tab[:, 1])
            self.inv_chi_tilde_numpy = None  # set by runner.build_model (Vibration's twin)
        self.gpl = np.empty(n)
        self.J = np.zeros((5, n))
        self.geo = self.layout.geo
        self.args = (self.P, self.C, self.prof, self.X, self.geo)  # what every kernel takes after (t, y)
        self.vibrated = bool(np.any(self.prof != 0.0))
        self.set_segment(0.0, 1.0, 0.0)

    def set_segment(self, t_ref, g0, g1):
        """The forcing of a time segment: g(t) = g0 + g1 (t - t_ref), ρ_i(t) = prof_i g(t).
        ``time_dependent``: whether the right side then depends on t (a ramp)."""
        self.C[[C_TREF, C_G0, C_G1]] = t_ref, g0, g1
        self._update_time_dependence()

    def set_loading(self, t_ref, v0, v1, amplitude=0.0, omega=0.0):
        """The load-point velocity of a time segment [m/s]: v(t) = v0 + v1 (t - t_ref)
        + amplitude sin(omega t) (``loading``)."""
        self.C[[C_VREF, C_V, C_V1, C_VA, C_VW]] = t_ref, v0, v1, amplitude, omega
        self.v = float(v0)
        self._update_time_dependence()

    def set_pressure(self, P, G_p):
        """New material parameters P (packed at a new p: τ changes) and G_p = k h / p."""
        self.P[:] = P
        self.C[C_GP] = float(G_p)

    def set_pressure_ramp(self, t_ref, p0, p1, kh=0.0, a=0.0, rho_g=0.0):
        """p(t) = p0 + p1 (t - t_ref) [Pa] in the current segment (p1 = 0: constant, as set
        by ``set_pressure``); kh [Pa] (k h, or G), a [-] and ρ_g [kg/m³] give kh/p and τ."""
        self.C[[C_PREF, C_P0, C_P1, C_KH, C_A, C_RHOG, C_PDOT]] = (
            t_ref, p0, p1, kh, a, rho_g, p1 / p0 if p1 else 0.0)
        self._update_time_dependence()

    def set_time(self, t):
        """τ, G/p and ṗ/p at time t (only a ramp of p changes them)."""
        pressure_at(t, self.P, self.C)

    def pressure(self, t):
        """p(t) [Pa] in the current segment (``set_pressure_ramp``)."""
        C = self.C
        return C[C_P0] + C[C_P1] * (t - C[C_PREF]) if C[C_P1] != 0.0 else C[C_P0]

    @property
    def G_p(self):
        """k h / p [-] at the time of the last kernel call (``set_time``)."""
        return self.C[C_GP]

    @property
    def pdot(self):
        """ṗ/p [1/s] at the time of the last kernel call (0 off a ramp of p)."""
        return self.C[C_PDOT]

    def velocity(self, t):
        """v(t) [m/s] in the current segment."""
        C = self.C
        return C[C_V] + C[C_V1] * (t - C[C_VREF]) + C[C_VA] * math.sin(C[C_VW] * t)

    def displacement(self, t0, t1):
        """∫ v dt [m] from t0 to t1 within the current segment."""
        C = self.C
        out = C[C_V] * (t1 - t0) + 0.5 * C[C_V1] * ((t1 - C[C_VREF]) ** 2 - (t0 - C[C_VREF]) ** 2)
        if C[C_VA] != 0.0:
            out += C[C_VA] / C[C_VW] * (math.cos(C[C_VW] * t0) - math.cos(C[C_VW] * t1))
        return out

    def _update_time_dependence(self):
        C = self.C
        self.time_dependent = bool((C[C_G1] != 0.0 and self.vibrated) or C[C_V1] != 0.0
                                   or C[C_VA] != 0.0 or C[C_P1] != 0.0)

    def rho(self, t):
        """ρ(z_i, t) [-] in the current segment."""
        return self.prof * (self.C[C_G0] + self.C[C_G1] * (t - self.C[C_TREF]))

    def rhs(self, y, out=None, t=0.0):
        """dy/dt at time t for y = [χ_0..χ_{N-1}, μ, s]."""
        out = np.empty_like(y) if out is None else out
        return layer_rhs(t, y, *self.args, out, self.gpl)

    def jacobian(self, y, f, t=0.0):
        """Fill f = dy/dt and the Jacobian rows ``J``; returns (J, ∂μ̇/∂μ)."""
        return self.J, layer_jacobian(t, y, *self.args, f, self.gpl, self.J)

    def jacobian_values(self, y, f, t=0.0):
        """Nonzeros of the Jacobian at y (order of ``jacobian_pattern``); fills f = dy/dt."""
        J, j_mu = self.jacobian(y, f, t)
        return jacobian_values(J, j_mu, self.h / self.G_p, self.pdot)

    def jacobian_dense(self, y, t=0.0):
        """Dense (N+2)×(N+2) Jacobian (tests)."""
        n = self.n
        Jd = np.zeros((n + 2, n + 2))
        Jd[jacobian_pattern(n)] = self.jacobian_values(y, np.empty_like(y), t)
        return Jd

    def atol_vector(self, atol):
        """Absolute tolerance per component: atol on χ and μ, atol·h [m] on the slip."""
        vec = np.full(self.n + 2, float(atol))
        vec[self.n + 1] = atol * self.h
        return vec

    def plastic_rate(self, y, rho=None, t=0.0):
        """γ̇pl(z) [1/s] of state y at ρ(z) (default: the current segment's at time t)."""
        rho = self.rho(t) if rho is None else rho
        self.set_time(t)
        lay = self.layout
        return plastic_rate_array(lay.mu(y), lay.chi(y), rho, self.P, np.empty(self.n))

    def mean(self, x):
        """Layer average ⟨x⟩ [same unit] of cell values (``layout.Layout.mean``)."""
        return self.layout.mean(x)

    def slip_rate(self, gpl, y=None) -> float:
        """h⟨γ̇pl⟩ [m/s] of a plastic-rate profile (``y``: unused, the cells are fixed)."""
        return self.h * self.mean(gpl)


_cache.end()
