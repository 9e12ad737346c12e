"""One compiled RODAS4 step of the layer system (the hot loop of ``solvers.Rodas4``).

RODAS4 (Hairer & Wanner, Solving ODEs II, §IV.7; coefficients of rodas.f): with
M = I/(γΔt) - J, stages M k_i = f(y + Σ a_ij k_j) + Σ (c_ij/Δt) k_j, y_new = y + Σ... =
the sixth stage state plus k_6 (stiffly accurate), error estimate k_6, continuous
extension y(θ) = (1-θ) y + θ (y_new + (1-θ)(d_1 + θ d_2)). Written as one numba
function so that a step costs its arithmetic and no Python overhead.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .layer import layer_jacobian, layer_rhs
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
C = np.array([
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
def attempt(y, dt, rho, ichit, P, friction, vibration, D0, ell2, G_p, v, h, rtol, atol,
            fdl, fd, fdu, du2, ipiv, w, scal, dl, dd, du, bcol, crow, gpl, k, kd, f0, u,
            y_new):
    """One RODAS4 step of size dt from y. Fills y_new and kd (dense coefficients).

    Returns the error norm (RMS over χ(z), μ and slip, each weighted equally), or
    SINGULAR if the step matrix is singular, or INVALID if y_new is not finite or has χ ≤ 0.
    """
    m = y.size
    n = m - 2
    dmu = layer_jacobian(y, rho, ichit, P, friction, vibration, D0, ell2, G_p, v, h,
                         f0, gpl, dl, dd, du, bcol, crow)
    if _factor(y, dl, dd, du, bcol, crow, dmu, GAMMA * dt, h / G_p,
               fdl, fd, fdu, du2, ipiv, w, scal) >= 0:
        return SINGULAR
    _solve(f0, crow, fdl, fd, fdu, du2, ipiv, w, scal, k[0])
    for i in range(1, 6):
        for j in range(m):
            acc = y[j]
            for s in range(i):
                acc += A[i, s] * k[s, j]
            u[j] = acc
        layer_rhs(u, rho, ichit, P, friction, vibration, D0, ell2, G_p, v, h, f0, gpl)
        for j in range(m):
            acc = f0[j]
            for s in range(i):
                acc += C[i, s] / dt * k[s, j]
            f0[j] = acc
        _solve(f0, crow, fdl, fd, fdu, du2, ipiv, w, scal, k[i])
    e_chi = 0.0
    valid = True
    for j in range(m):
        y_new[j] = u[j] + k[5, j]
        yn = y_new[j]
        if not math.isfinite(yn) or (j < n and yn <= 0.0):
            valid = False
        sc = atol + rtol * max(abs(y[j]), abs(yn))
        if j == n + 1:
            sc = atol * h + rtol * max(abs(y[j]), abs(yn))
        e = k[5, j] / sc
        if j < n:
            e_chi += e * e
        elif j == n:
            e_mu = e * e
        else:
            e_s = e * e
    if not valid:
        return INVALID
    for r in range(2):
        for j in range(m):
            acc = 0.0
            for s in range(5):
                acc += H[r, s] * k[s, j]
            kd[r, j] = acc
    return math.sqrt((e_chi / n + e_mu + e_s) / 3.0)


_cache.end()
