"""One compiled RODAS4 step of the layer system (the hot loop of ``integrators.rodas4``).

RODAS4 (Hairer & Wanner, Solving ODEs II, §IV.7; coefficients of rodas.f): with
M = I/(γΔt) - J, stages M k_i = f(t + c_i Δt, y + Σ a_ij k_j) + Σ (c_ij/Δt) k_j
+ γ_i Δt ∂f/∂t, y_new = the sixth stage state plus k_6 (stiffly accurate), error
estimate k_6, continuous extension y(θ) = (1-θ) y + θ (y_new + (1-θ)(d_1 + θ d_2)).
Written as one numba function so that a step costs its arithmetic and no Python
overhead; no library offers a Rosenbrock method that takes a structured (bordered
tridiagonal) linear solve.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .layer import C_G1, C_GP, C_H, C_P1, C_PDOT, C_V1, C_VA, layer_jacobian, layer_rhs
from .linalg import _factor, _solve

from . import _cache

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

GAMMA = 0.25
A = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [1.544, 0.0, 0.0, 0.0, 0.0],
    [0.9466785280815826, 0.2557011698983284, 0.0, 0.0, 0.0],
    [3.314825187068521, 2.896124015972201, 0.9986419139977817, 0.0, 0.0],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 0.0],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0],
])
C_ = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [-5.6688, 0.0, 0.0, 0.0, 0.0],
    [-2.430093356833875, -0.2063599157091915, 0.0, 0.0, 0.0],
    [-0.1073529058151375, -9.594562251023355, -20.47028614809616, 0.0, 0.0],
    [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160, 0.0],
    [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
     -6.058818238834054],
])
H = np.array([
    [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
     1.025137723295662],
    [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
     -6.594389125716872],
])
CT = np.array([0.0, 0.386, 0.21, 0.63, 1.0, 1.0])  # stage times (non-autonomous terms)
D = np.array([0.25, -0.1043, 0.1035, -0.03620000000000023, 0.0, 0.0])  # ∂f/∂t weights
SINGULAR, INVALID = -1.0, -2.0


@nb.njit(cache=True)
def error_norm(err, y, y_new, rtol, atol, h):
    """RMS over χ(z), μ and slip with equal weight for the field and each scalar; the
    weights are atol + rtol max(|y|, |y_new|) (atol·h [m] on the slip)."""
    m = y.size
    n = m - 2
    e_chi = e_mu = e_s = 0.0
    for j in range(m):
        sc = (atol * h if j == n + 1 else atol) + rtol * max(abs(y[j]), abs(y_new[j]))
        e = err[j] / sc
        if j < n:
            e_chi += e * e
        elif j == n:
            e_mu = e * e
        else:
            e_s = e * e
    return math.sqrt((e_chi / n + e_mu + e_s) / 3.0)


@nb.njit(cache=True, inline="always")
def stage_state(y, k, i, u):
    """u = y + Σ_{s<i} a_is k_s, the state of stage i."""
    for j in range(y.size):
        acc = y[j]
        for s in range(i):
            acc += A[i, s] * k[s, j]
        u[j] = acc


@nb.njit(cache=True, inline="always")
def stage_rhs(f, k, i, dt, td, ft):
    """f += Σ_{s<i} (c_is/Δt) k_s [+ γ_i Δt ∂f/∂t]: the right side of stage i's solve."""
    for j in range(f.size):
        acc = f[j]
        for s in range(i):
            acc += C_[i, s] / dt * k[s, j]
        if td and D[i] != 0.0:
            acc += dt * D[i] * ft[j]
        f[j] = acc


@nb.njit(cache=True, inline="always")
def dense(k, kd):
    """The continuous extension's coefficients d_1, d_2 from the stages."""
    for r in range(2):
        for j in range(kd.shape[1]):
            acc = 0.0
            for s in range(5):
                acc += H[r, s] * k[s, j]
            kd[r, j] = acc


@nb.njit(cache=True, inline="always")
def count_attempt(stats, jacs, td):
    """``base.STATS`` counters of one attempt that evaluated ``jacs`` Jacobians."""
    stats[3] += jacs
    stats[4] += 1
    stats[2] += (6 if td else 5) + jacs
    stats[5] += 6


@nb.njit(cache=True, inline="always")
def controller_factor(e, ctl):
    """``StepSizeController.factor``: ctl = (safety, exponent, fmin, fmax)."""
    return ctl[0] * e ** ctl[1] if e > 0 else ctl[3]


@nb.njit(cache=True)
def jacobian(t, y, P, C, prof, X, geo, J, fy, gy, jac):
    """What every attempted step from (t, y) shares: the Jacobian rows J, fy = f(t, y),
    gy = γ̇pl(z) at (t, y) and jac = (∂μ̇/∂μ, h/(G/p), ṗ/p) at t; jac[3] = 1 marks them
    as evaluated."""
    jac[0] = layer_jacobian(t, y, P, C, prof, X, geo, fy, gy, J)
    jac[1] = C[C_H] / C[C_GP]
    jac[2] = C[C_PDOT]
    jac[3] = 1.0


@nb.njit(cache=True)
def attempt(t, y, dt, P, C, prof, X, geo, rtol, atol, J, jac, fy, gy, LU, ipiv, scal, gpl, k,
            kd, f0, u, ft, y_new, t_new, eager):
    """One RODAS4 step of size dt from (t, y). Fills y_new and kd (dense coefficients).

    J, jac, fy, gy hold ``jacobian`` at (t, y) if jac[3] = 1, else it is evaluated first
    (a rejected attempt leaves them for the next one). With ``eager``, an accepted attempt
    (error norm ≤ 1) evaluates them at (t_new, y_new), for the next step (one compiled
    call per attempt: at N = 1 a second call cost as much as the step).

    Stages are evaluated at t + c_i dt; where the forcing varies within the segment
    (a ramp of ρ, v or p, a sinusoid on v) the γ_i dt ∂f/∂t terms are added, ∂f/∂t by a forward
    difference in t. Returns the error norm (``error_norm`` of k_6), or SINGULAR if the
    step matrix is singular, or INVALID if y_new is not finite or has χ ≤ 0.
    """
    if jac[3] != 1.0:
        jacobian(t, y, P, C, prof, X, geo, J, fy, gy, jac)
    m = y.size
    n = m - 2
    h = C[C_H]
    for j in range(m):
        f0[j] = fy[j]
    j_mu, h_over_Gp, pdot = jac[0], jac[1], jac[2]  # at t (the stages below move C)
    td = C[C_G1] != 0.0 or C[C_V1] != 0.0 or C[C_VA] != 0.0 or C[C_P1] != 0.0
    if td:
        dtf = (t + 1e-7 * max(dt, 1e-12)) - t  # the increment t + dtf really has
        if dtf == 0.0:  # t so large that 1e-7 dt is below its last bit
            dtf = np.nextafter(t, math.inf) - t
        layer_rhs(t + dtf, y, P, C, prof, X, geo, ft, gpl)
        for j in range(m):
            ft[j] = (ft[j] - fy[j]) / dtf
            f0[j] += dt * D[0] * ft[j]
    if _factor(y, J, j_mu, GAMMA * dt, h_over_Gp, pdot, LU, ipiv, scal) >= 0:
        return SINGULAR
    _solve(f0, J[4], LU, ipiv, scal, k[0])
    for i in range(1, 6):
        stage_state(y, k, i, u)
        layer_rhs(t + CT[i] * dt, u, P, C, prof, X, geo, f0, gpl)
        stage_rhs(f0, k, i, dt, td, ft)
        _solve(f0, J[4], LU, ipiv, scal, k[i])
    valid = True
    for j in range(m):
        y_new[j] = u[j] + k[5, j]
        if not math.isfinite(y_new[j]) or (j < n and y_new[j] <= 0.0):
            valid = False
    if not valid:
        return INVALID
    dense(k, kd)
    e = error_norm(k[5], y, y_new, rtol, atol, h)
    if e <= 1.0:
        jac[3] = 0.0
        if eager:
            jacobian(t_new, y_new, P, C, prof, X, geo, J, fy, gy, jac)
    return e


_cache.end()
