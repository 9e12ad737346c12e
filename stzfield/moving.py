"""A grid that moves with the shear band (r-adaptivity): the right side, its Jacobian, the
bordered band solves and the RODAS4 steps of the moving-mesh layer, compiled.

State, interleaved so that the Jacobian is banded (half-bandwidth ``KL``):

    y = [χ_0, x_1, χ_1, x_2, …, x_{N-1}, χ_{N-1}, μ, s]

N cells between the nodes 0 = x_0 < x_1 < … < x_N = h [m] (the walls hold still), widths
Δ_i = x_{i+1} − x_i [m] and centres c_i [m].

Mesh: the moving-mesh PDE MMPDE5 with a local normalisation (Huang & Russell, *Adaptive
Moving Mesh Methods*, 2011, ch. 2), relaxing in τ [s] towards equidistribution of M Δ,

    ẋ_j = N²/(π² τ) (M_j Δ_j − M_{j−1} Δ_{j−1}) / ((M_j + M_{j−1})/2),   j = 1 … N−1,

with the monitor M_i = min(1 + h |∂zχ|_i / β, cap) (|∂zχ|_i the difference over the cells
i ± 1), smoothed once by (1, 2, 1)/4: β sets how strongly the cells gather where χ is
steep, cap how much narrower than h/N they may become.

χ, in its finite-volume form on moving cells (Reynolds transport):

    χ̇_i = S_i + [F_{i+1} − F_i + ẋ_{i+1}(χ̂_{i+1} − χ_i) − ẋ_i(χ̂_i − χ_i)] / Δ_i,
    F_j = D_j (χ_j − χ_{j−1}) / (c_j − c_{j−1}),  D_j = D0 + ℓ²(|γ̇pl_{j−1}| + |γ̇pl_j|)/2,

F and ẋ zero at the walls; χ̂_j, the χ a moving node sweeps over, is the upwind cell's
minmod-limited linear reconstruction at the node (MUSCL: TVD, second order where χ is
smooth; the upwind cell's own value gives only first order after the first slip event).
S_i and γ̇pl_i are the package's local rates (``terms.local_rate``), with the vibration
ρ_i = ρ_w f(c_i) g(t) at the cell's moving centre (``vibration``'s profiles f). μ̇ = (G/p)(v/h −
Σ Δ_i γ̇pl_i / h) [− μṗ/p] and ṡ = Σ Δ_i γ̇pl_i. With the nodes at rest on the uniform
grid this is ``layer.layer_rhs`` up to round-off (tests/test_moving.py); Σ χ_i Δ_i changes
by Σ Δ_i S_i alone (the flux and swept terms telescope).

The Jacobian: the local rates' derivatives are analytic; the transport part (the flux, swept
and mesh terms, which hold no transcendental call) by coloured central differences over
2 KL + 1 groups of columns (a Rosenbrock step needs J itself: with one-sided differences
the event times moved with the difference step), a χ column carrying its γ̇pl along its
analytic derivative, a node column the change of ρ at its two cells' centres (∂/∂ρ by
central differences of the local rates); the μ and s rows, which see every cell, analytic.
``stzfield.run`` integrates a scene with grid.spacing = 'moving' by ``MovingRodas4`` (the
state above, its nodes stored as the file's ``z_edges``); ``simulate`` is the direct call
for one segment of forcing, ``plot_kymograph`` draws its χ(z, t) and γ̇pl(z, t).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numba as nb
import numpy as np

from . import _cache
from .errors import SceneError, SolverError
from .integrators.rodas4 import Rodas4
from .layer import (C_D0, C_ELL2, C_FLAGS, C_G0, C_G1, C_GP, C_H, C_P1, C_PDOT, C_TREF, C_V1,
                    C_VA, inv_chi_tilde, load_point_velocity, pressure_at)
from .linalg import gbtrf, gbtrs
from .rodas import (CT, D, GAMMA, INVALID, SINGULAR, controller_factor, count_attempt, dense,
                    stage_rhs, stage_state)
from .sampling import critical_points
from .terms import DIFFUSION, STAGED_MIN, VIBRATION, local_rate, local_rates

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

KL = 7  # a band row depends on the columns within 7 of its own (tested)
DELTA = 1e-5  # relative step of the coloured (central) differences
# slots of the mesh parameters ``mp``: τ, β, cap; the vibration profile (``profile_of``:
# its kind, ρ_w, L and a table of m rows z, f), and where χ̃'s table (``layer.inv_chi_tilde``)
# starts in mp
M_TAU, M_BETA, M_CAP, M_KIND, M_RHOW, M_L, M_M, M_X = range(8)
PROFILE_KINDS = ("uniform", "bottom", "top", "both", "table")
# rows of r: 0-5 the local rates, 6 ρ, 7 1/χ̃, 8-15 and 16-23 the same at ρ(1 ± DELTA)
# (``jacobian``), 24 ∂ρ/∂c, 25 ∂S/∂x and 26 ∂γ̇pl/∂x of either node of a cell
R_ROWS = 27


@nb.njit(cache=True)
def _profile(c, h, mp):
    """(ρ_w f(c), ρ_w f'(c)) at a position c [m] (``vibration``'s profiles; a table:
    linear between its rows)."""
    kind, rw, L = int(mp[M_KIND]), mp[M_RHOW], mp[M_L]
    if kind == 0:
        return rw, 0.0
    if kind == 1:
        e = math.exp(-c / L)
        return rw * e, -rw * e / L
    if kind == 2:
        e = math.exp(-(h - c) / L)
        return rw * e, rw * e / L
    if kind == 3:
        a, b = math.exp(-c / L), math.exp(-(h - c) / L)
        return rw * (a + b), rw * (b - a) / L
    m = int(mp[M_M])
    z, f = mp[M_X + 1:M_X + 1 + m], mp[M_X + 1 + m:M_X + 1 + 2 * m]
    k = 0
    while k < m - 2 and z[k + 1] <= c:
        k += 1
    slope = (f[k + 1] - f[k]) / (z[k + 1] - z[k])
    return rw * (f[k] + slope * (c - z[k])), rw * slope


@nb.njit(cache=True)
def _local(mu, chi, rho, icht, P, effects, out):
    """``terms.local_rates`` into out[0:6] (cell by cell below ``STAGED_MIN``)."""
    n = chi.size
    if n >= STAGED_MIN:
        local_rates(mu, chi, rho, icht, P, effects, out)
    else:
        for i in range(n):
            q = local_rate(mu, chi[i], rho[i], icht[i], P, effects)
            for k in range(6):
                out[k, i] = q[k]


@nb.njit(cache=True)
def _rates(t, y, n, P, C, mp, g, chi, r):
    """The local rates of every cell into r[0:6] (S, ∂S/∂μ, ∂S/∂χ, γ̇pl, ∂γ̇pl/∂μ,
    ∂γ̇pl/∂χ) at ρ_i = ρ_w f(c_i) g, the vibration at the cell's centre c_i (r[6], r[7]:
    ρ and 1/χ̃(ρ); r[24]: ∂ρ_i/∂c_i)."""
    pressure_at(t, P, C)
    effects = int(C[C_FLAGS])
    mu = y[2 * n - 1]
    rho, icht, drho = r[6], r[7], r[24]
    h = C[C_H]
    for i in range(n):
        chi[i] = y[2 * i]
    if effects & VIBRATION:
        X = mp[int(mp[M_X]):]
        for i in range(n):
            lo = y[2 * i - 1] if i > 0 else 0.0
            hi = y[2 * i + 1] if i < n - 1 else h
            f, df = _profile(0.5 * (lo + hi), h, mp)
            rho[i], drho[i] = f * g, df * g
            icht[i] = inv_chi_tilde(rho[i], C, X)
    else:
        rho[:] = 0.0
        icht[:] = 0.0
        drho[:] = 0.0
    _local(mu, chi, rho, icht, P, effects, r)


@nb.njit(cache=True)
def cell_rates(t, y, g, P, C, mp, ws, r):
    """``_rates`` of state y at time t with the schedule's value g (the sampler's
    right-continuous g(t) at a switch); returns γ̇pl [1/s] (r[3])."""
    n = (y.size - 1) // 2
    o = 9 * (n + 1)
    _rates(t, y, n, P, C, mp, g, ws[o:o + n], r)
    return r[3]


@nb.njit(cache=True)
def uniform(y, n):
    """χ the same in every cell (to the bit)."""
    for i in range(1, n):
        if y[2 * i] != y[0]:
            return False
    return True


@nb.njit(cache=True)
def _minmod_slope(y, cen, i, n):
    """The minmod of the one-sided slopes of χ at cell i (0 in the walls' cells)."""
    if i == 0 or i == n - 1:
        return 0.0
    a = (y[2 * i] - y[2 * i - 2]) / (cen[i] - cen[i - 1])
    b = (y[2 * i + 2] - y[2 * i]) / (cen[i + 1] - cen[i])
    if a * b <= 0.0:
        return 0.0
    return a if abs(a) < abs(b) else b


@nb.njit(cache=True)
def transport(y, g, n, C, mp, ws, out):
    """The band rows of f less the local source (module docstring): ẋ_j in the node rows,
    the flux and swept terms over Δ_i in the χ rows; g: γ̇pl of the cells [1/s]. Leaves
    the nodes, widths and centres in ws[0:n+1], ws[n+1:2n+1], ws[2n+1:3n+1]; ws: at least
    9 (n + 1) floats."""
    h = C[C_H]
    X, dz, cen = ws[0:n + 1], ws[n + 1:2 * n + 1], ws[2 * n + 1:3 * n + 1]
    M0, M = ws[3 * n + 1:4 * n + 1], ws[4 * n + 1:5 * n + 1]
    xd, F, hat = ws[5 * n + 1:6 * n + 2], ws[6 * n + 2:7 * n + 3], ws[7 * n + 3:8 * n + 4]
    X[0], X[n] = 0.0, h
    for j in range(1, n):
        X[j] = y[2 * j - 1]
    for i in range(n):
        dz[i] = X[i + 1] - X[i]
        cen[i] = 0.5 * (X[i + 1] + X[i])
    tau, beta, cap = mp[M_TAU], mp[M_BETA], mp[M_CAP]
    for i in range(n):
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        grad = abs(y[2 * b] - y[2 * a]) / (cen[b] - cen[a]) if b > a else 0.0
        M0[i] = min(1.0 + h * grad / beta, cap)
    for i in range(n):
        M[i] = 0.25 * (M0[max(i - 1, 0)] + 2.0 * M0[i] + M0[min(i + 1, n - 1)])
    k = n * n / (math.pi ** 2 * tau) if tau > 0.0 and not uniform(y, n) else 0.0
    diffusion = int(C[C_FLAGS]) & DIFFUSION
    D0, ell2 = C[C_D0], C[C_ELL2]
    xd[0] = xd[n] = F[0] = F[n] = hat[0] = hat[n] = 0.0
    for j in range(1, n):
        xd[j] = k * (M[j] * dz[j] - M[j - 1] * dz[j - 1]) / (0.5 * (M[j] + M[j - 1]))
        if diffusion:
            F[j] = ((D0 + 0.5 * ell2 * (abs(g[j - 1]) + abs(g[j])))
                    * (y[2 * j] - y[2 * j - 2]) / (cen[j] - cen[j - 1]))
        else:
            F[j] = 0.0
        up = j if xd[j] > 0.0 else j - 1
        hat[j] = y[2 * up] + (X[j] - cen[up]) * _minmod_slope(y, cen, up, n)
    for i in range(n):
        c = y[2 * i]
        out[2 * i] = (F[i + 1] - F[i] + xd[i + 1] * (hat[i + 1] - c)
                      - xd[i] * (hat[i] - c)) / dz[i]
    for j in range(1, n):
        out[2 * j - 1] = xd[j]


def ws_floats(n: int) -> int:
    """The work space the kernels take: the transport's 9 (n + 1) floats, then χ, n unused,
    y + dy, γ̇pl + dγ̇pl and two rows of transport terms."""
    return 18 * n + 12


@nb.njit(cache=True)
def rhs(t, y, P, C, mp, ws, r, f):
    """f = dy/dt at time t (module docstring); r[0:6] the cells' local rates (``_rates``)."""
    n = (y.size - 1) // 2
    o_chi = 9 * (n + 1)
    _rates(t, y, n, P, C, mp, C[C_G0] + C[C_G1] * (t - C[C_TREF]), ws[o_chi:o_chi + n], r)
    transport(y, r[3], n, C, mp, ws, f)
    dz = ws[n + 1:2 * n + 1]
    total = 0.0
    for i in range(n):
        f[2 * i] += r[0, i]
        total += dz[i] * r[3, i]
    h = C[C_H]
    f[2 * n - 1] = C[C_GP] * (load_point_velocity(t, C) / h - total / h)
    if C[C_P1] != 0.0:
        f[2 * n - 1] -= y[2 * n - 1] * C[C_PDOT]
    f[2 * n] = total
    return f


@nb.njit(cache=True)
def _depth_derivatives(t, y, n, P, C, mp, ws, r):
    """Where ρ varies with depth: r[25], r[26] = ∂S_i/∂x, ∂γ̇pl_i/∂x for either node x of
    cell i (½ ∂ρ_i/∂c_i times ∂/∂ρ by central differences of the local rates at
    ρ(1 ± DELTA), 1/χ̃ with them); r[0:8] of (t, y) on entry. False (rows zeroed) where
    ρ does not depend on the nodes."""
    r[25, :] = 0.0
    r[26, :] = 0.0
    if not (int(C[C_FLAGS]) & VIBRATION) or mp[M_KIND] == 0.0:
        return False
    X = mp[int(mp[M_X]):]
    o = 9 * (n + 1)
    chi = ws[o:o + n]
    mu = y[2 * n - 1]
    effects = int(C[C_FLAGS])
    any_ = False
    for side, base in ((1.0, 8), (-1.0, 16)):
        for i in range(n):
            rho = r[6, i] * (1.0 + side * DELTA)
            r[base + 6, i] = rho
            r[base + 7, i] = inv_chi_tilde(rho, C, X)
        _local(mu, chi, r[base + 6], r[base + 7], P, effects, r[base:base + 8])
    for i in range(n):
        d = r[14, i] - r[22, i]
        if r[24, i] != 0.0 and d != 0.0:
            r[25, i] = 0.5 * r[24, i] * (r[8, i] - r[16, i]) / d
            r[26, i] = 0.5 * r[24, i] * (r[11, i] - r[19, i]) / d
            any_ = True
    return any_


@nb.njit(cache=True)
def jacobian(t, y, P, C, mp, ws, r, f, Jb, bord, jm):
    """f at (t, y) and the Jacobian (module docstring): Jb the band part in LAPACK band
    storage (∂f_row/∂y_col at Jb[KL + row − col, col]); bord rows ∂f_band/∂μ, ∂μ̇/∂y_band,
    ∂ṡ/∂y_band; jm[0:2] = (∂μ̇/∂μ, ∂ṡ/∂μ), jm[3:5] = cell 0's ∂S/∂χ, ∂S/∂μ (jm[2]:
    ``attempt``'s mark)."""
    n = (y.size - 1) // 2
    nb_ = 2 * n - 1
    h = C[C_H]
    rhs(t, y, P, C, mp, ws, r, f)
    a = 9 * (n + 1)
    yp, gp = ws[a + 2 * n:a + 4 * n + 1], ws[a + 4 * n + 1:a + 5 * n + 1]
    T0, T1 = ws[a + 5 * n + 1:a + 7 * n + 2], ws[a + 7 * n + 2:a + 9 * n + 3]
    g = r[3]
    depth = _depth_derivatives(t, y, n, P, C, mp, ws, r)
    transport(y, g, n, C, mp, ws, T0)
    dz = ws[n + 1:2 * n + 1]
    bcol, crow, srow = bord[0], bord[1], bord[2]
    sdmu = 0.0
    for i in range(n):
        srow[2 * i] = dz[i] * r[5, i]
        sdmu += dz[i] * r[4, i]
    for j in range(1, n):
        srow[2 * j - 1] = g[j - 1] - g[j] + dz[j - 1] * r[26, j - 1] + dz[j] * r[26, j]
    Gp = C[C_GP]
    for c in range(nb_):
        crow[c] = -Gp / h * srow[c]
    jm[1] = sdmu
    jm[3], jm[4] = r[2, 0], r[1, 0]  # for a uniform layer (``solve``)
    jm[0] = -Gp / h * sdmu - (C[C_PDOT] if C[C_P1] != 0.0 else 0.0)
    Jb[:, :] = 0.0
    K = 2 * KL + 1
    Tm, step = np.empty(nb_ + 2), np.empty(nb_)
    for colour in range(min(K, nb_)):
        for side in (1.0, -1.0):
            yp[:] = y
            gp[:] = g
            for c in range(colour, nb_, K):
                if c % 2 == 0:
                    yp[c] += side * DELTA * max(abs(y[c]), 1e-3)
                    gp[c // 2] += r[5, c // 2] * (yp[c] - y[c])
                else:
                    yp[c] += side * DELTA * h / n
                    if depth:  # γ̇pl of the node's two cells moves with ρ(c_i)
                        j = (c + 1) // 2
                        gp[j - 1] += r[26, j - 1] * (yp[c] - y[c])
                        gp[j] += r[26, j] * (yp[c] - y[c])
                step[c] = yp[c] - y[c] if side > 0.0 else step[c] + (y[c] - yp[c])
            transport(yp, gp, n, C, mp, ws, T1 if side > 0.0 else Tm)
        for c in range(colour, nb_, K):
            for row in range(max(0, c - KL), min(nb_, c + KL + 1)):
                Jb[KL + row - c, c] = (T1[row] - Tm[row]) / step[c]
            if c % 2 == 0:
                Jb[KL, c] += r[2, c // 2]
            elif depth:
                Jb[KL - 1, c] += r[25, (c - 1) // 2]
                Jb[KL + 1, c] += r[25, (c + 1) // 2]
    mu = y[2 * n - 1]
    dmu = (mu + DELTA * max(abs(mu), 1e-3)) - mu
    for i in range(n):
        gp[i] = g[i] + r[4, i] * dmu
    transport(y, gp, n, C, mp, ws, T1)
    for row in range(nb_):
        bcol[row] = (T1[row] - T0[row]) / dmu
    for i in range(n):
        bcol[2 * i] += r[1, i]
    transport(y, g, n, C, mp, ws, T1)  # leaves the geometry of y in ws


@nb.njit(cache=True)
def factor(y, Jb, bord, jm, gdt, AB, ipiv, w, sc):
    """Factorise M = I/(γΔt) − J (band part by ``linalg.gbtrf``; w = B⁻¹ ∂f_band/∂μ and the
    Schur complement of μ in sc[0]). Returns the index of a zero pivot, or −1.

    A uniform layer: where χ is the same in every cell the nodes hold still (``transport``)
    and a stage whose right side is uniform too is solved on that invariant subspace
    (χ, μ, s; sc[2:5]), because the band elimination would return cell-to-cell round-off,
    which the localisation instability of a slip event amplifies into a spurious band
    (as ``_factor`` of the fixed grid does)."""
    nb_ = Jb.shape[1]
    n = (nb_ + 1) // 2
    inv = 1.0 / gdt
    AB[:KL, :] = 0.0
    for q in range(2 * KL + 1):
        for c in range(nb_):
            AB[KL + q, c] = -Jb[q, c]
    for c in range(nb_):
        AB[2 * KL, c] += inv
    sc[1] = gdt
    alpha = inv - jm[3]
    csum = 0.0
    for i in range(n):
        csum += bord[1, 2 * i]
    sc[2] = 1.0 if uniform(y, n) and alpha != 0.0 and alpha * (inv - jm[0]) != csum * jm[4] else 0.0
    sc[3], sc[4] = alpha, csum
    bad = gbtrf(KL, KL, AB, ipiv)
    if bad >= 0:
        return bad
    w[:] = bord[0]
    gbtrs(KL, KL, AB, ipiv, w)
    cw = 0.0
    for c in range(nb_):
        cw += bord[1, c] * w[c]
    sc[0] = inv - jm[0] - cw
    return nb_ if sc[0] == 0.0 else -1


@nb.njit(cache=True)
def _uniform_rhs(b, n):
    for i in range(n):
        if b[2 * i] != b[0]:
            return False
    for j in range(1, n):
        if b[2 * j - 1] != 0.0:
            return False
    return True


@nb.njit(cache=True)
def solve(b, bord, jm, AB, ipiv, w, sc, out):
    """out = M⁻¹ b with the factors of ``factor``: band part, μ by its Schur complement,
    s by its row (on a uniform layer with a uniform b: the three unknowns χ, μ, s)."""
    nb_ = w.size
    n = (nb_ + 1) // 2
    if sc[2] == 1.0 and _uniform_rhs(b, n):
        alpha, csum, bmu = sc[3], sc[4], jm[4]
        zmu = (b[nb_] + csum * b[0] / alpha) / (1.0 / sc[1] - jm[0] - csum * bmu / alpha)
        zc = (b[0] + bmu * zmu) / alpha
        ssum = 0.0
        for i in range(n):
            out[2 * i] = zc
            ssum += bord[2, 2 * i]
        for j in range(1, n):
            out[2 * j - 1] = 0.0
        out[nb_] = zmu
        out[nb_ + 1] = sc[1] * (b[nb_ + 1] + ssum * zc + jm[1] * zmu)
        return out
    for c in range(nb_):
        out[c] = b[c]
    gbtrs(KL, KL, AB, ipiv, out[:nb_])
    cu = 0.0
    for c in range(nb_):
        cu += bord[1, c] * out[c]
    zmu = (b[nb_] + cu) / sc[0]
    sx = 0.0
    for c in range(nb_):
        out[c] += w[c] * zmu
        sx += bord[2, c] * out[c]
    out[nb_] = zmu
    out[nb_ + 1] = sc[1] * (b[nb_ + 1] + sx + jm[1] * zmu)
    return out


@nb.njit(cache=True)
def error_norm(err, y, y_new, rtol, atol, h):
    """RMS with equal weight for χ(z), the nodes, μ and s; weights atol + rtol max(|y|,
    |y_new|) (atol·h [m] on the nodes and the slip)."""
    m = y.size
    nb_ = m - 2
    n = (m - 1) // 2
    e = np.zeros(4)
    for j in range(m):
        node = j < nb_ and j % 2 == 1
        sc = (atol * h if node or j == nb_ + 1 else atol) + rtol * max(abs(y[j]), abs(y_new[j]))
        q = err[j] / sc
        e[0 if j < nb_ and not node else (1 if node else j - nb_ + 2)] += q * q
    if n == 1:
        return math.sqrt((e[0] + e[2] + e[3]) / 3.0)
    return math.sqrt((e[0] / n + e[1] / (n - 1) + e[2] + e[3]) / 4.0)


@nb.njit(cache=True)
def valid(y, h):
    """Finite, χ > 0 in every cell and the nodes in order strictly inside (0, h)."""
    m = y.size
    n = (m - 1) // 2
    for j in range(m):
        if not math.isfinite(y[j]):
            return False
    for i in range(n):
        if y[2 * i] <= 0.0:
            return False
    last = 0.0
    for j in range(1, n):
        if not y[2 * j - 1] > last:
            return False
        last = y[2 * j - 1]
    return last < h


@nb.njit(cache=True)
def attempt(t, y, dt, P, C, mp, ws, r, rtol, atol, Jb, bord, jm, fy, AB, ipiv, w, sc, k, kd,
            f0, u, ft, y_new, t_new, eager):
    """One RODAS4 step of size dt from (t, y): ``rodas.attempt``'s stages (its stage
    helpers) with this module's right side and solves. jm[2] = 1 marks Jb, bord, jm, fy as evaluated at
    (t, y). Returns the error norm, SINGULAR or INVALID (``valid``)."""
    if jm[2] != 1.0:
        jacobian(t, y, P, C, mp, ws, r, fy, Jb, bord, jm)
        jm[2] = 1.0
    m = y.size
    h = C[C_H]
    for j in range(m):
        f0[j] = fy[j]
    td = C[C_G1] != 0.0 or C[C_V1] != 0.0 or C[C_VA] != 0.0 or C[C_P1] != 0.0
    if td:
        dtf = (t + 1e-7 * max(dt, 1e-12)) - t
        if dtf == 0.0:
            dtf = np.nextafter(t, math.inf) - t
        rhs(t + dtf, y, P, C, mp, ws, r, ft)
        for j in range(m):
            ft[j] = (ft[j] - fy[j]) / dtf
            f0[j] += dt * D[0] * ft[j]
    if factor(y, Jb, bord, jm, GAMMA * dt, AB, ipiv, w, sc) >= 0:
        return SINGULAR
    solve(f0, bord, jm, AB, ipiv, w, sc, k[0])
    for i in range(1, 6):
        stage_state(y, k, i, u)
        if not valid(u, h):  # a stage state with χ <= 0 or crossed nodes
            return INVALID
        rhs(t + CT[i] * dt, u, P, C, mp, ws, r, f0)
        stage_rhs(f0, k, i, dt, td, ft)
        solve(f0, bord, jm, AB, ipiv, w, sc, k[i])
    for j in range(m):
        y_new[j] = u[j] + k[5, j]
    if not valid(y_new, h):
        return INVALID
    dense(k, kd)
    e = error_norm(k[5], y, y_new, rtol, atol, h)
    if e <= 1.0:
        jm[2] = 0.0
        if eager:
            jacobian(t_new, y_new, P, C, mp, ws, r, fy, Jb, bord, jm)
            jm[2] = 1.0
    return e



IST_T, IST_T_OLD, IST_H, IST_LAST, IST_BOUND, IST_MAX, IST_MIN, IST_DEND = range(8)  # ist slots
OUT_SMALL, OUT_SDOT = 10, 11  # slots of ``step``'s out after the extrema


@nb.njit(cache=True)
def step(ist, y, y_old, P, C, mp, ws, r, rtol, atol, Jb, bord, jm, fy, AB, ipiv, w, sc, k,
         kd, f0, u, ft, y_new, stats, ctl, out):
    """One accepted step, as ``Rodas4.step`` takes it with its ``StepSizeController`` (ctl =
    its safety, exponent, fmin, fmax; no growth right after a rejection, a failed attempt
    divides the step by 4), in one compiled call. ist: t, t_old, next step
    size, last step size, t_bound, max_step, min_step; stats: ``base.STATS`` counters. out:
    the extrema of μ (count, then t, μ and +1 for a maximum or −1 for a minimum of each, at
    most three): one at the step's start where μ' changes sign across it (the sampler's
    ``peak_at_start``; μ'(1) of the step before in ist[IST_DEND], 0 before the first), then
    those inside the step on its continuous extension; out[OUT_SMALL] the smallest cell [m]
    and out[OUT_SDOT] ṡ [m/s] at the step's end (NaN after the last step, which evaluates
    no Jacobian). Returns 0, or 1 if the step size collapsed (its size in
    ist[IST_LAST])."""
    t, bound = ist[IST_T], ist[IST_BOUND]
    h = min(ist[IST_H], ist[IST_MAX])
    m = y.size
    rejected = False
    td = C[C_G1] != 0.0 or C[C_V1] != 0.0 or C[C_VA] != 0.0 or C[C_P1] != 0.0
    while True:
        last = t + h >= bound or bound - (t + h) < 1e-3 * h
        if last:
            h = bound - t
        if not h >= ist[IST_MIN] * max(1.0, abs(t)):
            ist[IST_LAST] = h
            return 1
        fresh = jm[2] == 1.0
        e = attempt(t, y, h, P, C, mp, ws, r, rtol, atol, Jb, bord, jm, fy, AB, ipiv, w, sc,
                    k, kd, f0, u, ft, y_new, bound if last else t + h, not last)
        # nfev: right sides (a Jacobian's transport passes aside)
        count_attempt(stats, (0 if fresh else 1) + (1 if (not last) and 0.0 <= e <= 1.0 else 0),
                      td)
        if e < 0.0 or not math.isfinite(e):
            stats[1] += 1
            h = 0.25 * h
            rejected = True
            continue
        if e <= 1.0:
            break
        stats[1] += 1
        h = h * min(1.0, max(ctl[2], controller_factor(e, ctl)))
        rejected = True
    fac = controller_factor(e, ctl)
    ist[IST_T_OLD] = t
    ist[IST_T] = bound if last else t + h
    ist[IST_H] = h * (min(1.0, fac) if rejected else min(ctl[3], max(ctl[2], fac)))
    ist[IST_LAST] = h
    stats[0] += 1
    n = (m - 1) // 2
    imu = 2 * n - 1
    c0 = y[imu]
    for j in range(m):
        y_old[j] = y[j]
        y[j] = y_new[j]
    a, b = kd[0, imu], kd[1, imu]  # μ(θ) = c0 + c1 θ + c2 θ² + c3 θ³ (``Rodas4.mu_cubic``)
    c1, c2, c3 = (y[imu] - c0) + a, b - a, -b
    q = 0
    end_d1 = ist[IST_DEND]
    if c1 * end_d1 < 0.0:
        out[1], out[2], out[3] = t, c0, 1.0 if end_d1 > 0.0 else -1.0
        q = 1
    nc, th1, th2 = critical_points(c1, 2.0 * c2, 3.0 * c3)
    for p in range(nc):
        th = th1 if p == 0 else th2
        out[1 + 3 * q] = t + th * (ist[IST_T] - t)
        out[2 + 3 * q] = ((c3 * th + c2) * th + c1) * th + c0
        out[3 + 3 * q] = 1.0 if 2.0 * c2 + 6.0 * c3 * th < 0.0 else -1.0
        q += 1
    out[0] = q
    ist[IST_DEND] = c1 + 2.0 * c2 + 3.0 * c3
    small = min(y[1], C[C_H] - y[2 * n - 3]) if n > 1 else C[C_H]
    for j in range(1, n - 1):
        small = min(small, y[2 * j + 1] - y[2 * j - 1])
    out[OUT_SMALL] = small
    out[OUT_SDOT] = fy[m - 1] if jm[2] == 1.0 else math.nan
    return 0


_cache.end()


class MeshLayout:
    """The views of a moving-mesh state (``layout.Layout``'s methods, for y of this module)."""

    moving, uniform = True, False

    def __init__(self, n: int, h: float):
        self.n, self.h = int(n), float(h)
        self.size = 2 * self.n + 1

    def chi(self, y):
        """χ of the cells [-]."""
        return y[..., 0:2 * self.n:2]

    def nodes(self, y):
        """All N + 1 node positions x_0 = 0 … x_N = h [m]."""
        y = np.asarray(y)
        inner = y[..., 1:2 * self.n - 1:2]
        shape = inner.shape[:-1] + (1,)
        return np.concatenate([np.zeros(shape), inner, np.full(shape, self.h)], axis=-1)

    def dz(self, y):
        """Cell widths Δ_i [m]."""
        return np.diff(self.nodes(y), axis=-1)

    def z(self, y):
        """Cell centres c_i [m]."""
        x = self.nodes(y)
        return 0.5 * (x[..., 1:] + x[..., :-1])

    def mu(self, y):
        """μ [-]."""
        return y[..., 2 * self.n - 1]

    def slip(self, y):
        """slip s [m]."""
        return y[..., 2 * self.n]

    def pack(self, chi, mu, slip=0.0, nodes=None) -> np.ndarray:
        """The state of χ(z), μ, s on the given nodes (None: N uniform cells)."""
        n = self.n
        x = np.linspace(0.0, self.h, n + 1) if nodes is None else np.asarray(nodes, float)
        y = np.empty(self.size)
        y[0:2 * n:2] = np.broadcast_to(chi, (n,))
        y[1:2 * n - 1:2] = x[1:n]
        y[2 * n - 1], y[2 * n] = mu, slip
        return y


class MeshModel:
    """The moving-mesh layer of a scene (``check_scene``): its kernels' arguments and work
    space. tau [s]: relaxation time of the mesh (0 holds it still); beta [-]: how strongly
    the cells gather where χ is steep (smaller: more); cap [-]: cells at most about this many
    times narrower than h/N."""

    def __init__(self, scene, tau=1e-3, beta=4.0, cap=16.0):
        from .runner import build_model

        check_scene(scene, switches=True)
        for name, x, lo, allowed in (("tau", tau, 0.0, "a number >= 0 [s]"),
                                     ("beta", beta, None, "a number > 0"),
                                     ("cap", cap, 1.0, "a number >= 1 (or inf)")):
            try:
                v = float(x)
            except (TypeError, ValueError):
                v = math.nan
            ok = v >= lo if lo is not None else v > 0
            if not (ok and (math.isfinite(v) or name == "cap" and v == math.inf)) \
                    or isinstance(x, (bool, str)):
                raise SceneError(f"moving mesh: {name} = {x!r} is not allowed; use {allowed}")
        tau, beta, cap = float(tau), float(beta), float(cap)
        from .vibration import Vibration

        self.vib = Vibration(scene)
        layer = build_model(scene, self.vib)
        self.layer = layer
        self.n, self.h = layer.n, layer.h
        self.layout = MeshLayout(self.n, self.h)
        self.P, self.C = layer.P, layer.C
        self.mp = np.r_[[tau, beta, cap], profile_of(scene), layer.X]
        self.mp[M_X] = self.mp.size - layer.X.size
        self.ws = np.zeros(ws_floats(self.n))
        self.r = np.zeros((R_ROWS, self.n))
        self.vibrated = bool(self.vib.rho_w > 0.0)
        self.time_dependent = bool(self.C[C_G1] != 0.0 or self.C[C_V1] != 0.0
                                   or self.C[C_VA] != 0.0 or self.C[C_P1] != 0.0)

    @property
    def args(self):
        return self.P, self.C, self.mp, self.ws, self.r

    def rhs(self, y, out=None, t=0.0):
        """dy/dt at (t, y)."""
        return rhs(t, np.asarray(y, float), *self.args,
                   np.empty(self.layout.size) if out is None else out)

    FORCING = ("loading", "set_segment", "set_loading", "set_pressure", "set_pressure_ramp")

    def __getattr__(self, name):
        """The forcing of the layer (``runner.segmented`` sets it per segment): its loading
        and setters act on the layer's P and C, which the mesh's kernels read."""
        if name in MeshModel.FORCING:
            return getattr(self.__dict__["layer"], name)
        raise AttributeError(name)

    @classmethod
    def of(cls, scene) -> "MeshModel":
        """The model of a scene with grid.spacing = 'moving' (its grid.mesh_* keys)."""
        return cls(scene, scene["grid.mesh_tau"], scene["grid.mesh_beta"], scene["grid.mesh_cap"])

    def plastic_rate(self, y, rho=None, t=0.0):
        """γ̇pl of the cells [1/s] at time t, ρ right-continuous at a switch of the schedule
        (``rho``: unused; ρ is evaluated at the moving cells' centres)."""
        return cell_rates(t, np.asarray(y, float), self.vib.g(t) if self.vibrated else 0.0,
                          *self.args).copy()

    def slip_rate(self, gpl, y) -> float:
        """h⟨γ̇pl⟩ = Σ γ̇pl_i Δ_i [m/s] on the cells of state y."""
        return float(np.dot(gpl, self.layout.dz(y)))

    def pressure(self, t) -> float:
        """p(t) [Pa]."""
        return self.layer.pressure(t)

    def jacobian_dense(self, y, t=0.0) -> np.ndarray:
        """The whole Jacobian as a dense matrix (for tests)."""
        m = self.layout.size
        nb_ = m - 2
        Jb, bord, jm = np.zeros((2 * KL + 1, nb_)), np.zeros((3, nb_)), np.zeros(5)
        jacobian(t, np.asarray(y, float), *self.args, np.empty(m), Jb, bord, jm)
        J = np.zeros((m, m))
        for c in range(nb_):
            for row in range(max(0, c - KL), min(nb_, c + KL + 1)):
                J[row, c] = Jb[KL + row - c, c]
        J[:nb_, nb_] = bord[0]
        J[nb_, :nb_], J[nb_ + 1, :nb_] = bord[1], bord[2]
        J[nb_, nb_], J[nb_ + 1, nb_] = jm[0], jm[1]
        return J

    def initial_state(self, scene) -> np.ndarray:
        """χ(z, 0) of the scene on N uniform cells, μ(0), s = 0."""
        from .profiles import initial_chi

        return self.layout.pack(initial_chi(scene), scene["initial.mu"])


class MovingRodas4(Rodas4):
    """RODAS4 (``integrators.rodas4``) on the moving mesh: the same step-size control and
    continuous extension; each accepted step is one compiled call (``step``). ``out``
    after a step: ``step``'s extrema of μ, smallest cell and ṡ."""

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 max_step=np.inf, min_step=1e-18):
        from .integrators.base import STATS, Integrator, StepSizeController

        Integrator.__init__(self, model, t0, y0, t_bound, rtol, atol)
        m = model.layout.size
        nb_ = m - 2
        self.Jb, self.bord, self.jm = np.zeros((2 * KL + 1, nb_)), np.zeros((3, nb_)), np.zeros(5)
        self.AB, self.ipiv = np.zeros((3 * KL + 1, nb_)), np.zeros(nb_, np.int64)
        self.w, self.sc = np.zeros(nb_), np.zeros(5)
        self.k, self.kd = np.zeros((6, m)), np.zeros((2, m))
        self.f0, self.fu, self.ft, self.fy, self.y_new = (np.empty(m) for _ in range(5))
        self.counts, self.out = np.zeros(len(STATS), np.int64), np.zeros(12)
        c = StepSizeController(order=4)
        self.ctl = np.array([c.safety, c.exponent, c.fmin, c.fmax])
        self.ist = np.array([self.t, self.t, 0.0, math.nan, self.t_bound, float(max_step),
                             float(min_step), 0.0])
        self.ist[IST_H] = (first_step if first_step and math.isfinite(first_step)
                           else self._initial_step())
        self._g_now = None

    @property
    def stats(self) -> dict:
        from .integrators.base import STATS

        return {name: int(c) for name, c in zip(STATS, self.counts)}

    @stats.setter
    def stats(self, value):
        if hasattr(self, "counts"):
            self.counts[:] = [value[name] for name in value]

    @property
    def h(self) -> float:
        return float(self.ist[IST_H])

    def _initial_step(self):
        f = self.model.rhs(self.y, t=self.t)
        self.counts[2] += 1
        if not np.all(np.isfinite(f)):
            raise SolverError(f"the right side is not finite at t = {self.t:.9g} s; state at "
                              f"{self.where(self.y)}")
        h_ = self.model.h
        d0 = error_norm(self.y, self.y, self.y, self.rtol, self.atol, h_)
        d1 = error_norm(f, self.y, self.y, self.rtol, self.atol, h_)
        h = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        return min(h, self.t_bound - self.t, self.ist[IST_MAX]) if self.t_bound > self.t else h

    def step(self):
        ist = self.ist
        ist[IST_BOUND] = self.t_bound
        if step(ist, self.y, self.y_old, *self.model.args, self.rtol, self.atol, self.Jb,
                self.bord, self.jm, self.fy, self.AB, self.ipiv, self.w, self.sc, self.k,
                self.kd, self.f0, self.fu, self.ft, self.y_new, self.counts, self.ctl, self.out):
            self.collapsed(ist[IST_LAST])
        self.t, self.t_old, self.last_step = ist[IST_T], ist[IST_T_OLD], ist[IST_LAST]
        # the Jacobian at the step's end evaluated γ̇pl there (none after the last step)
        self._g_now = self.model.r[3].copy() if self.jm[2] == 1.0 else None

    @property
    def next_step(self) -> float:
        return float(self.ist[IST_H])

    def plastic_rate_now(self):
        """γ̇pl [1/s] at (t, y) from the step's last Jacobian (``jacobian``'s right side,
        the same call as ``MeshModel.plastic_rate``), or None."""
        return self._g_now

    def where(self, y) -> str:
        lay = self.model.layout
        chi, z = lay.chi(y), lay.z(y)
        bad = ~np.isfinite(chi) | (chi <= 0)
        i = int(np.argmax(bad)) if bad.any() else int(np.argmin(chi))
        return (f"cell {i} (z = {z[i]:.4g} m, width {lay.dz(y)[i]:.3g} m), χ = {chi[i]:.4g}, "
                f"μ = {lay.mu(y):.4g}")

    def check(self, y, when):
        """SolverError unless y is a valid state (``valid``)."""
        if not valid(np.asarray(y, float), self.model.h):
            raise SolverError(f"the moving mesh produced χ ≤ 0, crossed nodes or a non-finite "
                              f"state at t = {when:.9g} s: {self.where(y)}")

    def collapsed(self, h):
        raise SolverError(f"step size collapsed to {h:.3g} s at t = {self.t:.9g} s on the moving "
                          f"mesh; last state at {self.where(self.y)}; a larger tau or a smaller "
                          "cap may help (moving.simulate's arguments, scene keys grid.mesh_tau, "
                          "grid.mesh_cap)")


def profile_of(scene) -> np.ndarray:
    """The vibration profile's slots of ``mp`` (M_KIND … M_X, then a table's z and f); a
    table must cover the whole layer, where the moving cells' centres may go."""
    kind = scene["effects.vibration.profile"] if scene["effects.vibration.enabled"] else "uniform"
    rw = scene["effects.vibration.rho"] if scene["effects.vibration.enabled"] else 0.0
    z = f = np.zeros(0)
    if kind == "table":
        from .profiles import interpolate_table

        h, key = scene["loading.h"], "effects.vibration.profile_table"
        path = scene[key]
        try:
            interpolate_table(path, key, np.array([0.0, h]), "f", nonneg=True, h=h)
        except SceneError as err:
            if "must cover" not in str(err):
                raise
            raise SceneError(f"scene key '{key}' = {str(path)!r}: on a moving mesh the table must "
                             f"cover the whole layer [0, loading.h = {h:.6g} m], where the cells' "
                             "centres may go") from None
        data = np.loadtxt(path, ndmin=2, encoding="utf-8-sig")
        z, f = data[:, 0], data[:, 1]
    return np.r_[[PROFILE_KINDS.index(kind), rw, scene["effects.vibration.length"], z.size,
                  0.0], z, f]


def check_scene(scene, switches=False):
    """SceneError for what the moving mesh does not take: a refined start; switches of the
    forcing unless ``switches`` (``simulate`` runs one segment; ``stzfield run`` restarts
    the mesh at each, ``runner.segmented``)."""
    from .loading import Loading

    if scene["grid.spacing"] not in ("uniform", "moving"):
        raise SceneError(f"scene key 'grid.spacing' = {scene['grid.spacing']!r}: the moving "
                         "mesh starts from N uniform cells; use 'moving'")

    T = scene["loading.duration"]
    if not switches and Loading(scene).breaks(0.0, T):
        raise SceneError("scene keys 'loading.*': moving.simulate runs forcing without "
                         "switches only (no steps, holds or schedules); stzfield run takes "
                         "them with grid.spacing = 'moving'")


def simulate(scene, tau=1e-3, beta=4.0, cap=16.0, on_step=None, times=None) -> dict:
    """Run a scene on the moving mesh from t = 0 to loading.duration at solver.rtol,
    solver.atol; on_step(integ) after every accepted step (``MovingRodas4``: ``t``, ``y``,
    ``interpolate``, ``mu_cubic``; ``y`` is updated in place). Returns ``t``, ``y`` (the
    final state), the extrema of μ located on the continuous extension (``extrema_t`` [s],
    ``extrema_mu``, ``extrema_kind``: +1 maximum, −1 minimum), the solver ``stats``, the
    ``smallest_cell`` met [m], the ``wall`` time [s] and the ``model``; with ``times`` [s]
    (sorted, within the run) also ``times`` and ``states``, the states there from the
    continuous extension (``model.layout`` reads χ, the nodes, μ and s from them)."""
    from .scene import load_scene

    scene = load_scene(scene) if not hasattr(scene, "derive") else scene
    T = scene["loading.duration"]
    if times is not None:
        times = np.asarray(times, dtype=float)
        if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)) or \
                np.any(np.diff(times) < 0) or times[0] < 0 or times[-1] > T:
            raise SceneError(f"moving.simulate: times must be a sorted 1-D array within [0, "
                             f"loading.duration = {T!r} s]")
    check_scene(scene)
    model = MeshModel(scene, tau, beta, cap)
    y0 = model.initial_state(scene)
    t0 = time.perf_counter()
    integ = MovingRodas4(model, 0.0, y0, T, scene["solver.rtol"], scene["solver.atol"])
    t_ext, mu_ext, kind = [], [], []
    smallest = model.h / model.n
    out = integ.out
    states, k = (None, 0) if times is None else (np.empty((times.size, y0.size)), 0)
    while times is not None and k < times.size and times[k] <= 0.0:
        states[k] = y0
        k += 1
    while integ.t < integ.t_bound:
        integ.step()
        for q in range(int(out[0])):
            t_ext.append(out[1 + 3 * q])
            mu_ext.append(out[2 + 3 * q])
            kind.append(out[3 + 3 * q])
        smallest = min(smallest, out[OUT_SMALL])
        while times is not None and k < times.size and times[k] <= integ.t:
            states[k] = integ.y if times[k] == integ.t else integ.interpolate(times[k])
            k += 1
        if on_step is not None:
            on_step(integ)
    res = {"t": integ.t, "y": integ.y, "extrema_t": np.array(t_ext),
           "extrema_mu": np.array(mu_ext), "extrema_kind": np.array(kind),
           "stats": dict(integ.stats), "smallest_cell": smallest,
           "wall": time.perf_counter() - t0, "model": model}
    if times is not None:
        res.update(times=times, states=states)
    return res


def plot_kymograph(res, out, field="chi") -> Path:
    """A PNG of χ(z, t) (``field="chi"``) or γ̇pl(z, t) [1/s] (``"gamma_pl"``, log colours)
    on the moving cells of a ``simulate(..., times=...)`` result, with every eighth node's
    path drawn over it."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from .plots import _cell_grid, savefig

    if "states" not in res or field not in ("chi", "gamma_pl"):
        raise ValueError("plot_kymograph needs simulate(..., times=...) and field 'chi' or "
                         "'gamma_pl'")
    model, t, Y = res["model"], res["times"], res["states"]
    lay = model.layout
    nodes = lay.nodes(Y)
    if field == "chi":
        values, norm, label = lay.chi(Y), None, "χ [-]"
    else:
        values = np.array([model.plastic_rate(y) for y in Y])
        top = values.max()
        values = np.where(values > 0, values, np.nan)
        norm, label = (LogNorm(vmin=max(top * 1e-4, 1e-12), vmax=top) if top > 0 else None,
                       "γ̇pl [1/s]")
    Te, Ze = _cell_grid({"t": t, "z_edges": nodes}, slice(None))
    fig, ax = plt.subplots(figsize=(8, 4.2))
    mesh = ax.pcolormesh(Te, Ze, values, norm=norm, shading="flat", cmap="viridis")
    ax.plot(1e3 * t, 1e3 * nodes[:, ::8], color="w" if field == "chi" else "k", lw=0.4,
            alpha=0.6 if field == "chi" else 0.3)
    fig.colorbar(mesh, ax=ax, label=label)
    ax.set_xlabel("t [ms]")
    ax.set_ylabel("z [mm]")
    ax.set_title(f"moving mesh, N = {model.n} (lines: every 8th node)")
    return savefig(fig, Path(out), dpi=120)
