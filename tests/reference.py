"""The paper's two ODEs (eqs. 1-6, A11, A12, C1, C2), written from the paper alone.

Independent of stzfield: plain Python floats, scipy's brentq for χ̂(q) and scipy's
Radau. Used as the reference the package is tested against.
"""

import math

import numpy as np

from scipy.integrate import solve_ivp
from scipy.optimize import brentq

TABLE1 = dict(mu1=0.3, mu2=3.7e-3, a=3.5e-4, rho_g=1600.0, R0=1.0, A0=0.01, xi0=4e-3,
              tau_f=1.29e-2, G=109e6, eps0=1.5, epsZ=0.5, eps1=0.3, chi_hat0=0.3,
              chi_hat1=0.02, chi_hatA=0.33, A=2.0, q0=2.0)


def chi_hat(q, c=TABLE1):
    """χ̂(q) from q(χ̂) = q0 exp[-A/χ̂ - α_eff(χ̂)]; inf for q >= q0."""
    if q <= 0:
        return c["chi_hat0"]
    if q >= c["q0"]:
        return math.inf

    def g(x):  # ln q(χ̂) - ln q with χ̂ = χ̂0 + x
        ch = c["chi_hat0"] + x
        alpha = c["chi_hat1"] / x * math.exp(-3 * x / (c["chi_hatA"] - c["chi_hat0"]))
        return math.log(c["q0"]) - c["A"] / ch - alpha - math.log(q)

    hi = 1.0
    while g(hi) < 0:
        hi *= 2
    lo = 1e-300
    return c["chi_hat0"] + brentq(g, lo, hi, xtol=1e-300, rtol=1e-15, maxiter=1000)


def rates(mu, chi, v, p, h, rho=0.0, chi_tilde=0.25, c=TABLE1, k=None):
    """(μ̇, χ̇, γ̇pl) of the homogeneous model (k: loading stiffness [Pa/m], default G/h)."""
    tau = c["a"] * math.sqrt(c["rho_g"] / p)
    mu0 = c["mu1"] + c["mu2"] * math.exp(1 / chi)
    T = math.tanh(c["eps0"] * mu / (c["epsZ"] * chi))
    if rho == 0:
        m = T if (mu / mu0) * T < 1 else mu0 / mu  # (A12)
    else:  # (A11), smaller root written as 2T/(B + sqrt(B^2 - 4 (mu/mu0) T))
        B = 1 + (mu / mu0) * T + rho / (2 * c["R0"])
        m = 2 * T / (B + math.sqrt(B * B - 4 * (mu / mu0) * T))
    gpl = 4 * c["eps0"] * c["R0"] / tau * math.exp(-1 / chi) * (T - m)  # (1)
    q = tau * abs(gpl)
    ch = chi_hat(q, c)
    Gamma = 2 * mu / mu0 * c["R0"] * (T - m)  # (A9)
    xi = c["xi0"] * math.tanh((c["tau_f"] * gpl) ** 2)  # (6)
    dchi = 2 * c["eps0"] * mu0 * math.exp(-1 / chi) / (tau * c["eps1"]) * (
        Gamma * (1 - chi / ch) - xi * chi / ch)  # (5)
    if rho > 0:
        dchi += c["A0"] * rho / (tau * c["eps1"]) * (1 - math.exp(-q * q / rho) * chi / chi_tilde)
    dmu = (c["G"] / p * (v / h - gpl) if k is None  # (3)
           else k / p * (v - h * gpl))  # (3) with a loading stiffness k instead of G/h
    return dmu, dchi, gpl


def solve(duration, v=0.1, p=40e6, h=1e-3, mu0=0.001, chi0=0.18, rho=0.0, chi_tilde=0.25,
          rtol=1e-10, atol=1e-13, breaks=(), k=None):
    """Radau solution with dense output and the times of the stress peaks.

    ``rho`` and ``v`` are numbers or functions of t; ``breaks`` are times where they jump or
    kink (each segment between breaks is solved separately); ``k``: loading stiffness. Returns an object with
    ``sol(t)`` (rows μ, χ) and ``t_events[0]`` (stress peaks).

    ``p`` a function of t (a continuous normal-stress history): the state is the shear
    stress σ = μp instead of μ, with σ̇ = k (v - h γ̇pl) (k = G/h by default) and μ = σ/p(t),
    so the -μṗ/p of the package's μ equation is not written anywhere here.
    """
    rho_of_t = rho if callable(rho) else (lambda t: rho)
    v_of_t = v if callable(v) else (lambda t: v)
    if callable(p):
        return _solve_stress(duration, v_of_t, p, h, mu0, chi0, rho, chi_tilde, rtol, atol,
                             breaks, k)

    seg_end = [duration]

    def forcing(t):  # the segment's own values at its right end (steps are right-continuous)
        t = min(t, seg_end[0] - 1e-13 * seg_end[0])
        return v_of_t(t), rho_of_t(t)

    def f(t, y):
        vt, rt = forcing(t)
        dmu, dchi, _ = rates(y[0], y[1], vt, p, h, rt, chi_tilde, k=k)
        return [dmu, dchi]

    def peak(t, y):  # μ̇ = 0 going from loading to slip
        vt, rt = forcing(t)
        return rates(y[0], y[1], vt, p, h, rt, chi_tilde, k=k)[0]

    peak.direction = -1
    edges = [0.0, *sorted(b for b in breaks if 0 < b < duration), duration]
    y, pieces, peaks = [mu0, chi0], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        seg_end[0] = b
        seg = solve_ivp(f, (a, b), y, method="Radau", rtol=rtol, atol=atol,
                        dense_output=True, events=peak)
        assert seg.success, seg.message
        pieces.append((a, b, seg.sol))
        peaks.extend(seg.t_events[0])
        y = seg.y[:, -1]

    class Solution:
        pass

    res = Solution()
    res.sol, res.t_events = _joined(pieces), [np.array(peaks)]
    return res


def _joined(pieces, scale=None):
    """sol(t) of the segments' dense outputs (row 0 divided by ``scale(t)`` if given)."""
    def sol(t):
        t = np.asarray(t, dtype=float)
        out = np.empty((2,) + t.shape)
        for a, b, s in pieces:
            m = (t >= a) & (t <= b)
            if m.any():
                out[:, m] = s(t[m])
        if scale is not None:
            out[0] /= np.vectorize(scale)(t)
        return out

    return sol


def _solve_stress(duration, v_of_t, p_of_t, h, mu0, chi0, rho, chi_tilde, rtol, atol,
                  breaks, k):
    kk = TABLE1["G"] / h if k is None else k

    def f(t, y):
        sigma, chi = y
        p = p_of_t(t)
        _, dchi, gpl = rates(sigma / p, chi, v_of_t(t), p, h, rho, chi_tilde, k=k)
        return [kk * (v_of_t(t) - h * gpl), dchi]

    edges = [0.0, *sorted(b for b in breaks if 0 < b < duration), duration]
    y, pieces = [mu0 * p_of_t(0.0), chi0], []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = solve_ivp(f, (a, b), y, method="Radau", rtol=rtol, atol=atol, dense_output=True)
        assert seg.success, seg.message
        pieces.append((a, b, seg.sol))
        y = seg.y[:, -1]

    class Solution:
        pass

    res = Solution()
    res.sol, res.t_events = _joined(pieces, p_of_t), [np.array([])]
    return res
