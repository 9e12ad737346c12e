"""The terms of the local χ equation (paper eq. 5), one small piece each, and their switch.

    χ̇ = stz(μ, χ) + friction_noise(μ, χ) + vibration(μ, χ, ρ)   [+ ∂z(D ∂zχ), ``layer``]

Each term is a compiled kernel returning its rate and its partial derivatives with respect
to μ and χ, with a plain-numpy twin beside it (written from the paper, the reference the
compiled path is tested against). The terms share the cell's plastic strain rate and 1/χ̂
(``laws``), computed once per cell as a ``Cell`` tuple. Which terms run is one integer of
flags, built from the scene's ``effects.<name>.enabled`` keys (``flags``): a term whose flag
is off is not evaluated. To add a term (docs/extending.md has a worked example): its two
functions here, a flag in ``EFFECTS`` (and in ``FLOW_ONLY`` if it vanishes in jammed cells)
and a branch in ``rate_of`` (which ``local_rate`` and the layer's ``local_rates`` share) and
``numpy_local_rate``, its parameters in ``TERM_KEYS``, and its section of keys in
``scene``. The layer, the integrators, the py-pde PDE and the steady states take the
whole bundle (``layer.LayerModel``), so no other file changes.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from . import _cache
from .laws import (I_A0, I_EPS0, I_EPS1, I_EPSZ, I_MU1, I_MU2, I_Q0, I_R0, I_TAB, I_TAU,
                   I_TAUF, I_XI0, TAB_SIZE, first_guess, inv_chi_hat, inv_chi_hat_at,
                   ln_q0_over_q, numpy_inv_chi_hat, plastic_rate, plastic_rate_e, stz_density)

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

FRICTION_NOISE, VIBRATION, DIFFUSION = 1, 2, 4
EFFECTS = {"friction_noise": FRICTION_NOISE, "vibration": VIBRATION, "diffusion": DIFFUSION}
# Terms that vanish, with their derivatives, in a jammed cell (γ̇pl = 0, ρ = 0); diffusion is
# not local. A term missing here (the default for a new one) turns the jammed shortcut off.
FLOW_ONLY = FRICTION_NOISE | VIBRATION | DIFFUSION
# Parameters of terms that are not material parameters: scene keys packed after the
# material parameters in P (``params``), the kernel reading P[I_TERMS + k] for key k.
TERM_KEYS: tuple[str, ...] = ()
I_TERMS = I_TAB + TAB_SIZE


def flags(scene) -> int:
    """The effect flags of a scene: one bit per ``effects.<name>.enabled`` that is true."""
    return sum(bit for name, bit in EFFECTS.items() if scene[f"effects.{name}.enabled"])


def params(scene) -> np.ndarray:
    """The values of ``TERM_KEYS`` in the scene, appended to P by ``runner.build_model``."""
    return np.array([float(scene[k]) for k in TERM_KEYS], dtype=np.float64)


# ---------------------------------------------------------------------------------
# compiled terms
# ---------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def cell(mu, chi, rho, P):
    """What every term of one cell needs: (μ, χ, γ̇pl, ∂γ̇pl/∂μ, ∂γ̇pl/∂χ, E = e^{-1/χ},
    dE/dχ, q = τ|γ̇pl|, ∂q/∂μ, ∂q/∂χ, 1/χ̂(q), γ̇pl-weighted ∂(1/χ̂)/∂μ and ∂/∂χ).

    γ̇ ∂(1/χ̂)/∂x is formed as d(1/χ̂)/d ln q · ∂γ̇/∂x, finite also where q → 0.
    """
    return cell_of(mu, chi, plastic_rate(mu, chi, rho, P), P)


@nb.njit(cache=True, inline="always")
def cell_of(mu, chi, pr, P):
    """``cell`` from the tuple of ``laws.plastic_rate``."""
    q = P[I_TAU] * abs(pr[0])
    return cell_with(mu, chi, pr, q, inv_chi_hat(q, P), P)


@nb.njit(cache=True, inline="always")
def cell_with(mu, chi, pr, q, ich_pair, P):
    """``cell_of`` with q = τ|γ̇pl| and (1/χ̂, d(1/χ̂)/d ln q) = ``inv_chi_hat(q)`` given."""
    gpl, dg_mu, dg_chi, E, dE = pr
    ich, dich_dlnq = ich_pair
    tau_s = P[I_TAU] if gpl >= 0.0 else -P[I_TAU]
    return (mu, chi, gpl, dg_mu, dg_chi, E, dE, q, tau_s * dg_mu, tau_s * dg_chi,
            ich, dich_dlnq * dg_mu, dich_dlnq * dg_chi)


@nb.njit(cache=True, inline="always")
def stz(c, P):
    """Shear work into configurational disorder: μ γ̇pl (1 - χ/χ̂(q))/ε1, eq. (5) (the
    paper's (2ε0μ0e^{-1/χ}/(τε1)) Γ (1 - χ/χ̂) with Γ of (A9)). Returns (S, ∂S/∂μ, ∂S/∂χ)."""
    mu, chi, gpl, dg_mu, dg_chi = c[0], c[1], c[2], c[3], c[4]
    ich, g_dich_mu, g_dich_chi = c[10], c[11], c[12]
    eps1 = P[I_EPS1]
    one_m = 1.0 - chi * ich
    S = mu * gpl * one_m / eps1
    dS_mu = (gpl * one_m + mu * dg_mu * one_m - mu * chi * g_dich_mu) / eps1
    dS_chi = (mu * dg_chi * one_m - mu * gpl * ich - mu * chi * g_dich_chi) / eps1
    return S, dS_mu, dS_chi


@nb.njit(cache=True, inline="always")
def friction_noise(c, P):
    """-(2ε0/(τε1)) μ0 e^{-1/χ} ξ χ/χ̂(q), ξ = ξ0 tanh[(τ_f γ̇pl)²] (eqs. 5, 6), with
    μ0 e^{-1/χ} = μ1 e^{-1/χ} + μ2 (no overflow of e^{1/χ})."""
    chi, gpl, dg_mu, dg_chi, E, dE = c[1], c[2], c[3], c[4], c[5], c[6]
    ich, g_dich_mu, g_dich_chi = c[10], c[11], c[12]
    tf = P[I_TAUF]
    x = tf * gpl
    th = math.tanh(x * x)
    xi = P[I_XI0] * th
    dxi = P[I_XI0] * (1.0 - th * th) * 2.0 * x * tf
    dxi_mu, dxi_chi = dxi * dg_mu, dxi * dg_chi
    xi_g = P[I_XI0] * tf * x if abs(x) < 1e-4 else xi / gpl  # ξ/γ̇, finite as γ̇ → 0
    k = 2.0 * P[I_EPS0] / (P[I_TAU] * P[I_EPS1])
    m0e = P[I_MU1] * E + P[I_MU2]
    S = -k * m0e * xi * chi * ich
    dS_mu = -k * m0e * chi * (dxi_mu * ich + xi_g * g_dich_mu)
    dS_chi = -k * (P[I_MU1] * dE * xi * chi * ich + m0e * dxi_chi * chi * ich
                   + m0e * xi * ich + m0e * chi * xi_g * g_dich_chi)
    return S, dS_mu, dS_chi


@nb.njit(cache=True, inline="always")
def vibration(c, rho, inv_chi_tilde, P):
    """(A0 ρ/(τε1)) [1 - e^{-q²/ρ} χ/χ̃(ρ)], eq. (5) with χ̃(ρ) as derived in (B5) (eq. 5
    as printed shows χ̂(ρ)); zero for ρ = 0, written without dividing by ρ."""
    if rho <= 0.0:
        return 0.0, 0.0, 0.0
    chi, q, dq_mu, dq_chi = c[1], c[7], c[8], c[9]
    cv = P[I_A0] / (P[I_TAU] * P[I_EPS1])
    R = math.exp(-q * q / rho)
    rho_dR_mu, rho_dR_chi = -2.0 * q * R * dq_mu, -2.0 * q * R * dq_chi  # ρ ∂R/∂x
    S = cv * rho * (1.0 - R * chi * inv_chi_tilde)
    return S, -cv * inv_chi_tilde * chi * rho_dR_mu, -cv * inv_chi_tilde * (chi * rho_dR_chi + rho * R)


@nb.njit(cache=True)
def local_rate(mu, chi, rho, inv_chi_tilde, P, effects):
    """Local χ̇ [1/s] of eq. (5), the sum of the enabled terms, with γ̇pl [1/s]:
    (S, ∂S/∂μ, ∂S/∂χ, γ̇pl, ∂γ̇pl/∂μ, ∂γ̇pl/∂χ).

    A jammed cell (γ̇pl = 0 with zero derivatives, at ρ = 0) returns zeros at once when
    every enabled term is in ``FLOW_ONLY``: each of those vanishes there exactly, so the
    result is the same. Below μ0 the test costs one exp (about 12 ns a cell, against 140
    ns for a flowing cell: ``benchmarks/kernel_cells.py``); E = e^{-1/χ} is computed once.
    """
    shortcut = rho <= 0.0 and (effects & ~FLOW_ONLY) == 0
    E = stz_density(chi)
    if shortcut and below_yield(mu, E, P):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    pr = plastic_rate_e(mu, chi, E, rho, P)
    if shortcut and pr[0] == 0.0 and pr[1] == 0.0 and pr[2] == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return rate_of(cell_of(mu, chi, pr, P), rho, inv_chi_tilde, P, effects)


@nb.njit(cache=True, inline="always")
def below_yield(mu, E, P):
    """|μ| below μ0 = μ1 + μ2 e^{1/χ} (E = e^{-1/χ}) with a margin far above round-off, so
    that (μ/μ0) tanh(...) < 1 in floating point too: jammed without the tanh and the
    divisions."""
    return E * (abs(mu) - P[I_MU1]) < P[I_MU2] * (1.0 - 1e-12)


@nb.njit(cache=True, inline="always")
def rate_of(c, rho, inv_chi_tilde, P, effects):
    """``local_rate`` of the cell c (``cell``): the sum of the enabled terms."""
    S, dS_mu, dS_chi = stz(c, P)
    if effects & FRICTION_NOISE:
        s, s_mu, s_chi = friction_noise(c, P)
        S, dS_mu, dS_chi = S + s, dS_mu + s_mu, dS_chi + s_chi
    if effects & VIBRATION:
        s, s_mu, s_chi = vibration(c, rho, inv_chi_tilde, P)
        S, dS_mu, dS_chi = S + s, dS_mu + s_mu, dS_chi + s_chi
    return S, dS_mu, dS_chi, c[2], c[3], c[4]


STAGED_MIN = 16  # layers of fewer cells call ``local_rate`` per cell (no scratch arrays)


@nb.njit(cache=True)
def local_rates(mu, chi, rho, inv_chi_tilde, P, effects, out):
    """``local_rate`` of every cell of a layer at one μ, bit for bit, into the first six rows
    of out (at least 6 × n): out[k, i] = local_rate(μ, χ_i, ρ_i, 1/χ̃_i, P, effects)[k].

    The same arithmetic in stages, each a loop over the cells that its shortcuts have not
    settled (jammed cells at ρ = 0 leave after the first or second stage, when every
    enabled term is in ``FLOW_ONLY``): e^{-1/χ} and the yield test, the plastic rate,
    ln(q0/q), the first guess of χ̂, 1/χ̂, the terms. A flowing cell is one long chain of
    dependent operations (exp, tanh, log, a table, divisions, exp, tanh); in one loop body
    it is longer than the processor's out-of-order window, so the cells ran one after the
    other. Split, every stage is a short body whose cells overlap (about 1.3× faster per
    flowing cell; ``benchmarks/kernel_cells.py``). Written by hand: no library splits a
    scalar kernel into passes.
    """
    n = chi.size
    if n < STAGED_MIN:
        for i in range(n):
            r = local_rate(mu, chi[i], rho[i], inv_chi_tilde[i], P, effects)
            for k in range(6):
                out[k, i] = r[k]
        return out
    w = np.empty((8, n))
    E, dE, gp, gm, gc, q, x, u = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]
    idx = np.empty(n, np.int64)
    free = (effects & ~FLOW_ONLY) == 0
    m = 0
    for i in range(n):  # the yield test of ``local_rate``
        Ei = stz_density(chi[i])
        E[i] = Ei
        if free and rho[i] <= 0.0 and below_yield(mu, Ei, P):
            for k in range(6):
                out[k, i] = 0.0
        else:
            idx[m] = i
            m += 1
    k = 0
    tau = P[I_TAU]
    for j in range(m):
        i = idx[j]
        g, g_mu, g_chi, E[i], dE[i] = plastic_rate_e(mu, chi[i], E[i], rho[i], P)
        if free and rho[i] <= 0.0 and g == 0.0 and g_mu == 0.0 and g_chi == 0.0:
            for r in range(6):
                out[r, i] = 0.0
        else:
            gp[i], gm[i], gc[i] = g, g_mu, g_chi
            q[i] = tau * abs(g)
            idx[k] = i
            k += 1
    m = k
    q0 = P[I_Q0]
    log_q0 = math.log(q0)
    for j in range(m):  # ``laws.inv_chi_hat`` in its three steps
        i = idx[j]
        x[i] = ln_q0_over_q(q[i], q0, log_q0)
    for j in range(m):
        i = idx[j]
        u[i] = first_guess(x[i], P)
    for j in range(m):
        i = idx[j]
        u[i], x[i] = inv_chi_hat_at(q[i], x[i], u[i], P)  # now 1/χ̂, d(1/χ̂)/d ln q
    for j in range(m):
        i = idx[j]
        c = cell_with(mu, chi[i], (gp[i], gm[i], gc[i], E[i], dE[i]), q[i], (u[i], x[i]), P)
        r = rate_of(c, rho[i], inv_chi_tilde[i], P, effects)
        for k in range(6):
            out[k, i] = r[k]
    return out


# ---------------------------------------------------------------------------------
# numpy twins: the same equations in the paper's own form, the reference path
# ---------------------------------------------------------------------------------


def numpy_cell(mu, chi, rho, P):
    """(μ, χ, ρ, μ0, T, m, γ̇pl, q, 1/χ̂) with μ0 from (2), m from (A12) at ρ = 0 and
    from (A11) otherwise. No overflow protection: for moderate χ."""
    mu, chi, rho = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (mu, chi, rho)))
    tau = P[I_TAU]
    mu0 = P[I_MU1] + P[I_MU2] * np.exp(1 / chi)
    T = np.tanh(P[I_EPS0] * mu / (P[I_EPSZ] * chi))
    a = mu / mu0
    b = 1 + a * T + rho / (2 * P[I_R0])
    m_vib = 2 * T / (b + np.sqrt(np.maximum(b**2 - 4 * a * T, 0)))
    m_plain = np.where(a * T < 1, T, mu0 / np.where(mu == 0, 1, mu))
    m = np.where(rho > 0, m_vib, m_plain)
    gpl = 4 * P[I_EPS0] * P[I_R0] / tau * np.exp(-1 / chi) * (T - m)
    q = tau * np.abs(gpl)
    ich = numpy_inv_chi_hat(q.ravel(), P).reshape(q.shape)
    return dict(mu=mu, chi=chi, rho=rho, mu0=mu0, T=T, m=m, gpl=gpl, q=q, ich=ich)


def numpy_stz(c, P):
    Gamma = 2 * c["mu"] / c["mu0"] * P[I_R0] * (c["T"] - c["m"])  # (A9)
    pref = 2 * P[I_EPS0] * c["mu0"] * np.exp(-1 / c["chi"]) / (P[I_TAU] * P[I_EPS1])
    return pref * Gamma * (1 - c["chi"] * c["ich"])


def numpy_friction_noise(c, P):
    xi = P[I_XI0] * np.tanh((P[I_TAUF] * c["gpl"]) ** 2)  # (6)
    pref = 2 * P[I_EPS0] * c["mu0"] * np.exp(-1 / c["chi"]) / (P[I_TAU] * P[I_EPS1])
    return -pref * xi * c["chi"] * c["ich"]


def numpy_vibration(c, inv_chi_tilde, P):
    rho = c["rho"]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = np.where(rho > 0, np.exp(-(c["q"] ** 2) / np.where(rho > 0, rho, 1)), 0.0)
    return P[I_A0] * rho / (P[I_TAU] * P[I_EPS1]) * (1 - r * c["chi"] * inv_chi_tilde)


def numpy_local_rate(mu, chi, rho, inv_chi_tilde, P, effects):
    """(χ̇, γ̇pl) of eqs. (1), (2), (5), (6), (A11), (A12) with plain numpy: the twin of
    ``local_rate``."""
    with np.errstate(under="ignore"):
        c = numpy_cell(mu, chi, rho, P)
        S = numpy_stz(c, P)
        if effects & FRICTION_NOISE:
            S = S + numpy_friction_noise(c, P)
        if effects & VIBRATION:
            S = S + numpy_vibration(c, inv_chi_tilde, P)
        return S, c["gpl"]


_cache.end()
