"""Constitutive laws of the STZ model (Lieou, Elbanna & Carlson 2016, JGR 121, 1483).

The material laws of one cell: the plastic strain rate γ̇pl(μ, χ, ρ) (eq. 1 with the
root m of A10-A12) and 1/χ̂(q) (C1, C2), each a scalar numba kernel that also returns its
partial derivatives; the terms of the χ equation built on them are in ``terms``.
Parameters travel as one float64 array indexed by the ``I_*`` constants
(``pack_params``) so that the kernels are top-level functions that numba caches on
disk. ``numpy_inv_chi_hat`` is an independent scipy implementation (the reference).

Hard cases handled on purpose:

- χ ≤ 0 or e^{-1/χ} underflowing: the STZ density Λ/2 = e^{-1/χ} is taken as 0, the
  continuous limit χ → 0⁺; μ0 e^{-1/χ} = μ1 e^{-1/χ} + μ2 is used instead of μ0 so
  that e^{1/χ} never overflows.
- The root m (A11) is evaluated as 2T/(b + √disc) with disc expanded so that it has no
  cancellation, and T − m through a conjugate form that stays accurate when the two
  terms are nearly equal (ρ → 0 below yield, where T − m → 0).
- ρ = 0 gives the piecewise root (A12) exactly; ρ → 0⁺ is continuous with it.
- q ≥ q0: no χ̂ exists (χ̂ → ∞), only 1/χ̂ = 0 is used; q → 0: 1/χ̂ → 1/χ̂0.
- μ ≤ 0: T and m are odd in μ, so γ̇pl is odd and the shear work μγ̇pl ≥ 0.
"""

from __future__ import annotations

import functools
import math

import numba as nb
import numpy as np

from . import _cache

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

PARAM_NAMES = (
    "mu1", "mu2", "eps0", "epsZ", "eps1", "R0", "A0", "xi0", "tau_f",
    "chi_hat0", "chi_hat1", "chi_hatA", "A", "q0", "tau",
)  # fmt: skip
(I_MU1, I_MU2, I_EPS0, I_EPSZ, I_EPS1, I_R0, I_A0, I_XI0, I_TAUF,
 I_CH0, I_CH1, I_CHA, I_A, I_Q0, I_TAU) = range(len(PARAM_NAMES))  # fmt: skip


def inertial_time(a: float, rho_g: float, p: float) -> float:
    """τ = a √(ρ_g / p) [s], the inertial time of eq. (1)."""
    return a * math.sqrt(rho_g / p)


def pack_params(material: dict, p: float) -> np.ndarray:
    """Material parameters (Table 1, Appendix C), τ(p) and the χ̂ first-guess table as one
    float64 array (indices ``I_*``; the table from ``I_TAB`` on)."""
    values = dict(material)
    values["tau"] = inertial_time(material["a"], material["rho_g"], p)
    P = np.array([float(values[k]) for k in PARAM_NAMES], dtype=np.float64)
    return np.concatenate([P, _table(*(P[i] for i in TABLE_PARAMS))])


@functools.lru_cache(maxsize=32)
def _table(*values):
    """``build_table`` for the parameters it depends on (``TABLE_PARAMS``), kept: a fit
    repacks P for every model run, mostly with the same χ̂ parameters."""
    P = np.zeros(len(PARAM_NAMES))
    P[list(TABLE_PARAMS)] = values
    return build_table(P)


# ---------------------------------------------------------------------------------
# 1/χ̂(q): inverse of q(χ̂) = q0 exp[-A/χ̂ - α_eff(χ̂)]   (C1, C2)
# ---------------------------------------------------------------------------------


@nb.njit(cache=True)
def _log_q_ratio(u, P):
    """ln(q0/q) at χ̂ = χ̂0 + u, and its derivative with respect to u (C1, C2)."""
    ch0 = P[I_CH0]
    delta = P[I_CHA] - ch0
    chi_hat = ch0 + u
    damp = math.exp(-3.0 * u / delta)
    alpha = P[I_CH1] / u * damp
    f = P[I_A] / chi_hat + alpha
    df = -P[I_A] / (chi_hat * chi_hat) - alpha / u - 3.0 * alpha / delta
    return f, df


TAB_E0, TAB_E1 = -27, 10  # octaves of ln(q0/q) in the first-guess table: 2^-27 to 2^10
TAB_OCT = TAB_E1 - TAB_E0
TAB_SEGS = 2048  # segments the table can hold (``build_table`` shares them out)
TAB_SIZE = 2 * TAB_OCT + 4 * TAB_SEGS  # per octave (segments, first segment); 4 per segment
I_TAB = len(PARAM_NAMES)  # P[I_TAB:I_TAB + TAB_SIZE] holds the table
TABLE_PARAMS = (I_CH0, I_CH1, I_CHA, I_A)  # what the table depends on


@nb.njit(cache=True)
def _solve_w(target, w, P):
    """w = ln(χ̂ - χ̂0) with ln(q0/q)(χ̂) = target: bracketed Newton from the guess w.

    g(w) = ln(q0/q)(χ̂0 + e^w) - target decreases in w; a Newton step that leaves the
    bracket is replaced by bisection. Newton converges quadratically, so once a Newton
    step is below 1e-8 the next error is at round-off and the iteration stops.
    """
    w_lo, w_hi = -745.0, 745.0
    for _ in range(100):
        u = math.exp(w)
        f, df = _log_q_ratio(u, P)
        g = f - target
        if g == 0.0:
            break
        if g > 0.0:
            w_lo = w
        else:
            w_hi = w
        den = df * u  # 0 or not finite where χ̂A - χ̂0 is tiny and α_eff under/overflows
        w_new = w - g / den if den != 0.0 and math.isfinite(den) else math.nan
        newton = w_lo <= w_new <= w_hi
        if not newton:
            w_new = 0.5 * (w_lo + w_hi)
        step = w_new - w
        w = w_new
        if abs(step) <= (1e-8 if newton else 1e-14) * max(1.0, abs(w)):
            break
    return w


@nb.njit(cache=True, inline="always")
def _asymptotic_guess(target, P):
    """u from the asymptotes α_eff ≈ χ̂1/u (small u) and A/χ̂ (large u) of ln(q0/q)."""
    u_small = P[I_CH1] / target
    u_large = P[I_A] / target - P[I_CH0]
    return u_large if u_large > u_small else u_small


@nb.njit(cache=True, inline="always")
def first_guess(target, P):
    """u = χ̂ - χ̂0 at ln(q0/q) = target: the table's cubic on the segment that holds target,
    else the asymptotes.

    The segments split each octave [2^e, 2^{e+1}) of the target evenly (``build_table``),
    so the segment is found from the binary exponent and mantissa (frexp), without a log:
    the guess does not wait for anything but the target. 0 for target = 0 (q ≤ 0, q ≥ q0
    or q within round-off of q0, ``ln_q0_over_q``), where no root is sought
    (``inv_chi_hat_at`` returns the limits).
    """
    if target == 0.0:
        return 0.0
    if P.size >= I_TAB + TAB_SIZE and target > 0.0:
        m, e = math.frexp(target)  # target = m 2^e, 1/2 ≤ m < 1
        o = e - 1 - TAB_E0
        if 0 <= o < TAB_OCT:
            x = (m - 0.5) * (2.0 * P[I_TAB + 2 * o])
            j = int(x)
            t = x - j
            b = I_TAB + 2 * TAB_OCT + 4 * (int(P[I_TAB + 2 * o + 1]) + j)
            return (P[b] + t * (P[b + 1] + t * (P[b + 2] + t * P[b + 3]))) / target
    return _asymptotic_guess(target, P)


@nb.njit(cache=True)
def _root(target, w, P):
    """(u, v = u·target, dv/d target) at ln(q0/q) = target by Newton to round-off from the
    guess w = ln u."""
    w = _solve_w(target, _solve_w(target, w, P), P)
    u = math.exp(w)
    df = _log_q_ratio(u, P)[1]
    return u, u * target, u + (target / df if df != 0.0 and math.isfinite(df) else 0.0)


@nb.njit(cache=True)
def _octave(o, K, P, coef):
    """The cubic Hermite interpolants of v(x) = u(x)·x, u the root at x = ln(q0/q), on K
    equal segments of octave o, as coefficients c0..c3 in t = (x - x_j)/Δx (into coef), and
    their worst error in u at the segments' midpoints relative to a tenth of what
    ``_corrected`` accepts. v tends to A - χ̂0 x as x → 0 and to χ̂1 as x → ∞ (the asymptotes
    of ln(q0/q)), where a cubic is exact; u itself would be a power of x there."""
    base = 2.0 ** (TAB_E0 + o)
    dx = base / K
    k = 3.0 / (P[I_CHA] - P[I_CH0])
    u0, v0, m0 = _root(base, math.log(_asymptotic_guess(base, P)), P)
    m0 *= dx
    worst = 0.0
    for j in range(K):  # each root from its neighbour's
        u1, v1, m1 = _root(base + (j + 1) * dx, math.log(u0), P)
        m1 *= dx
        c = coef[4 * j:4 * j + 4]
        c[0], c[1] = v0, m0
        c[2] = 3.0 * (v1 - v0) - 2.0 * m0 - m1
        c[3] = 2.0 * (v0 - v1) + m0 + m1
        mid = base + (j + 0.5) * dx
        guess = (c[0] + 0.5 * (c[1] + 0.5 * (c[2] + 0.5 * c[3]))) / mid
        exact = _root(mid, math.log(guess if guess > 0.0 else _asymptotic_guess(mid, P)), P)[0]
        alpha = P[I_CH1] / exact * math.exp(-k * exact)  # the test of ``_corrected``
        allowed = 1e-7 * (min(exact, 1.0 / k) if alpha != 0.0 else exact)
        err = abs(guess - exact) / allowed if allowed > 0.0 else math.inf
        worst = max(worst, err if err == err else math.inf)
        u0, v0, m0 = u1, v1, m1
    return worst


@nb.njit(cache=True)
def build_table(P):
    """The first-guess table for the parameters in P[:I_TAB] (``_octave``): every octave
    starts with 16 segments, and the octave whose guess is worst gets twice as many until
    every guess is ten times closer than ``_corrected`` needs, the table is full, or
    doubling does not help (where a guess stays too far, ``inv_chi_hat`` falls back on
    Newton's iteration).
    Layout: per octave its number of segments and its first segment, then the segments."""
    K = np.full(TAB_OCT, 16)
    bad = np.empty(TAB_OCT)
    scratch = np.empty(4 * TAB_SEGS)
    for o in range(TAB_OCT):
        bad[o] = _octave(o, K[o], P, scratch)
    used = 16 * TAB_OCT
    while True:
        o = np.argmax(bad)
        if not bad[o] > 1.0:
            break
        worse = _octave(o, 2 * K[o], P, scratch) if used + K[o] <= TAB_SEGS else math.inf
        if not worse < bad[o]:  # full, or no better: there the fallback takes over
            bad[o] = -1.0
            continue
        used += K[o]
        K[o] *= 2
        bad[o] = worse
    out = np.zeros(TAB_SIZE)
    seg = 0
    for o in range(TAB_OCT):
        out[2 * o], out[2 * o + 1] = K[o], seg
        start = 2 * TAB_OCT + 4 * seg
        _octave(o, K[o], P, out[start:start + 4 * K[o]])
        seg += K[o]
    return out


@nb.njit(cache=True, inline="always")
def _corrected(target, u, P):
    """(1/χ̂, d ln(q0/q)/du) from the guess u by one evaluation of f = ln(q0/q) and
    its first three u-derivatives f1, f2, f3; (nan, nan) if u is not close enough.

    With g = f - target and e = -g/f1 the Newton step, the root is u + δ with
    δ = e - (f2/2f1) δ² - (f3/6f1) δ³ (the Taylor series of g, inverted); two
    substitutions from δ = e leave an error O(e⁴), and f1(u + δ) = f1 + f2 δ + f3 δ²/2
    + O(δ³). Accepted for |e| ≤ 1e-6 u and 3|e|/(χ̂A - χ̂0) ≤ 1e-6 (or α_eff = 0), where
    both errors are below round-off.
    """
    if not u > 0.0:
        return math.nan, math.nan
    ch0 = P[I_CH0]
    k = 3.0 / (P[I_CHA] - ch0)
    y = 1.0 / u
    x = 1.0 / (ch0 + u)
    Ax = P[I_A] * x
    alpha = P[I_CH1] * y * math.exp(-k * u)
    yk = y + k
    f1 = -(Ax * x + alpha * yk)
    r1 = 1.0 / f1
    e = (target - Ax - alpha) * r1
    if not (abs(e) <= 1e-6 * u and (abs(e) * k <= 1e-6 or alpha == 0.0)):
        return math.nan, math.nan
    s2 = yk * yk + y * y
    f2 = 2.0 * Ax * x * x + alpha * s2
    f3 = -6.0 * Ax * x * x * x - alpha * (yk * s2 + 2.0 * y * y * (2.0 * y + k))
    a = 0.5 * f2 * r1
    b = f3 * r1 / 6.0
    d = e - (a + b * e) * e * e
    d = e - (a + b * d) * d * d
    dx = d * x  # 1/(χ̂0 + u + δ) = x (1 - dx + dx²) to O(dx³), |dx| < 1e-6
    return x * (1.0 - dx * (1.0 - dx)), f1 + (f2 + 0.5 * f3 * d) * d


@nb.njit(cache=True)
def inv_chi_hat(q, P):
    """1/χ̂(q) and d(1/χ̂)/d(ln q) for q = τ|γ̇pl| ≥ 0 (C1, C2).

    The derivative is taken with respect to ln q because d(1/χ̂)/dq diverges like
    1/(q ln² q) as q → 0 while the products the Jacobian needs stay finite.

    ln(q0/q) = A/χ̂ + α_eff(χ̂) is decreasing in u = χ̂ - χ̂0 > 0. From the tabulated
    first guess of u (``build_table``) one fourth-order correction gives the root
    to round-off (``_corrected``); where the guess is poorer (beyond the table, or
    χ̂A - χ̂0 tiny) a bracketed Newton iteration in w does (``_solve_w``). For q ≥ q0 χ̂
    is infinite: 1/χ̂ = 0.
    """
    q0 = P[I_Q0]
    target = ln_q0_over_q(q, q0, math.log(q0))
    return inv_chi_hat_at(q, target, first_guess(target, P), P)


@nb.njit(cache=True, inline="always")
def ln_q0_over_q(q, q0, log_q0):
    """ln(q0/q) = ln q0 - ln q (log_q0 = ln q0; finite also for subnormal q), and 0 where
    q ≤ 0 or q ≥ q0: the target of ``inv_chi_hat``'s root."""
    return log_q0 - math.log(q) if not (q <= 0.0 or q >= q0) else 0.0


@nb.njit(cache=True, inline="always")
def inv_chi_hat_at(q, target, u, P):
    """``inv_chi_hat(q)`` from target = ``ln_q0_over_q(q)`` and the first guess
    u = ``first_guess(target, P)``: the limits, else the correction, else Newton's
    iteration."""
    if q <= 0.0:
        return 1.0 / P[I_CH0], 0.0
    if q >= P[I_Q0] or target == 0.0:  # target = 0: q within round-off of q0, χ̂ → ∞
        return 0.0, 0.0
    inv, df = _corrected(target, u, P)
    if not math.isfinite(df):
        w = _solve_w(target, math.log(u if u > 0.0 else _asymptotic_guess(target, P)), P)
        u = math.exp(w)
        inv = 1.0 / (P[I_CH0] + u)
        df = _log_q_ratio(u, P)[1]
    # d ln q / dχ̂ = -d ln(q0/q)/du
    return inv, inv * inv / df


# ---------------------------------------------------------------------------------
# Plastic strain rate, eq. (1) with the root m of (A10, A11)
# ---------------------------------------------------------------------------------


@nb.njit(cache=True, inline="always")
def stz_density(chi):
    """E = e^{-1/χ}, and 0 for χ ≤ 0 (the limit χ → 0⁺)."""
    return math.exp(-1.0 / chi) if chi > 0.0 else 0.0


@nb.njit(cache=True)
def plastic_rate(mu, chi, rho, P):
    """γ̇pl [1/s] of eq. (1) and its derivatives.

    γ̇pl = (4ε0R0/τ) e^{-1/χ} [T - m], T = tanh(ε0μ/(εZχ)), m the smaller root of
    (μ/μ0) m² - (1 + Tμ/μ0 + ρ/(2R0)) m + T = 0 (A10, A11), μ0 = μ1 + μ2 e^{1/χ} (2).

    Returns (γ̇pl, ∂γ̇pl/∂μ, ∂γ̇pl/∂χ, E, dE/dχ) with E = e^{-1/χ}.
    """
    return plastic_rate_e(mu, chi, stz_density(chi), rho, P)


@nb.njit(cache=True, inline="always")
def plastic_rate_e(mu, chi, E, rho, P):
    """``plastic_rate`` with E = e^{-1/χ} given (0 for χ ≤ 0), for callers that have it."""
    if E == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    dE = E / (chi * chi)
    mu1, mu2 = P[I_MU1], P[I_MU2]
    # 1/μ0 = E / (μ1 E + μ2): finite for every χ > 0
    m0e = mu1 * E + mu2
    imu0 = E / m0e
    a = mu * imu0
    k = P[I_EPS0] / P[I_EPSZ]
    T = math.tanh(k * mu / chi)
    # P_ = aT ≥ 0; disc = b² - 4aT expanded without cancellation
    Pa = a * T
    r = 0.5 * rho / P[I_R0]
    C = 4.0 * P[I_EPS0] * P[I_R0] / P[I_TAU]
    if r == 0.0:
        if Pa < 1.0:  # jammed (A12): T - m = 0 and its derivatives vanish exactly
            return 0.0, 0.0, 0.0, E, dE
        # flowing (A12): m = μ0/μ, so e^{-1/χ}(T - m) = ET - (μ1E + μ2)/μ, no root, no
        # division by E; clamped to the sign of μ where the difference rounds across 0
        imu = 1.0 / mu
        d = E * T - m0e * imu
        if (d < 0.0) != (mu < 0.0):
            d = 0.0
        sech2 = 1.0 - T * T
        kc = k / chi
        return (C * d, C * (E * sech2 * kc + m0e * imu * imu),
                C * (dE * (T - mu1 * imu) - E * sech2 * kc * mu / chi), E, dE)
    dimu0 = dE * mu2 / (m0e * m0e)
    da_mu, da_chi = imu0, mu * dimu0
    sech2 = 1.0 - T * T
    dT_mu, dT_chi = sech2 * k / chi, -sech2 * k * mu / (chi * chi)
    dP_mu = T * da_mu + a * dT_mu
    dP_chi = T * da_chi + a * dT_chi
    disc = (1.0 - Pa) ** 2 + 2.0 * r * (1.0 + Pa) + r * r
    s = math.sqrt(disc)
    w = 1.0 - Pa - r
    if s > 0.0:
        ds_mu, ds_chi = -w * dP_mu / s, -w * dP_chi / s
    else:  # the kink of (A12) at ρ = 0, aT = 1: one-sided derivative
        ds_mu, ds_chi = 0.0, 0.0
    B = 1.0 + Pa + r + s
    dB_mu, dB_chi = dP_mu + ds_mu, dP_chi + ds_chi
    # g = b + s - 2, written as 4r/(s + w) where b + s - 2 = s - w would cancel
    if w > 0.0:
        g = 4.0 * r / (s + w)
        dg_mu = -g * (ds_mu - dP_mu) / (s + w)
        dg_chi = -g * (ds_chi - dP_chi) / (s + w)
    else:
        g = s - w
        dg_mu, dg_chi = ds_mu + dP_mu, ds_chi + dP_chi
    d = T * g / B  # = T - m
    dd_mu = (dT_mu * g + T * dg_mu - d * dB_mu) / B
    dd_chi = (dT_chi * g + T * dg_chi - d * dB_chi) / B
    gpl = C * E * d
    return gpl, C * E * dd_mu, C * (dE * d + E * dd_chi), E, dE


# ---------------------------------------------------------------------------------
# Independent numpy/scipy reference (used by the PDE's numpy path and the tests)
# ---------------------------------------------------------------------------------


def numpy_inv_chi_hat(q, P):
    """1/χ̂(q) by scipy root bracketing of (C1, C2), elementwise."""
    from scipy.optimize import brentq

    ch0, ch1, chA, A, q0 = P[I_CH0], P[I_CH1], P[I_CHA], P[I_A], P[I_Q0]

    def log_q(chi_hat):
        alpha = ch1 / (chi_hat - ch0) * math.exp(-3 * (chi_hat - ch0) / (chA - ch0))
        return math.log(q0) - A / chi_hat - alpha

    q = np.atleast_1d(np.asarray(q, dtype=float))
    out = np.empty_like(q)
    for i, qi in enumerate(q):
        if qi <= 0:
            out[i] = 1 / ch0
        elif qi >= q0:
            out[i] = 0.0
        else:
            lo, hi = ch0 * (1 + 1e-15), 1.0
            while log_q(hi) < np.log(qi):
                hi *= 2
            # iterate in 1/χ̂ bracket via χ̂ itself: brentq on log q(χ̂) - log q
            ch = brentq(lambda c: log_q(c) - np.log(qi), lo, hi, xtol=1e-300, rtol=1e-15, maxiter=500)
            out[i] = 1 / ch
    return out


_cache.end()
