"""O(N) solves of the bordered tridiagonal systems of a stiff step (and of the moving
mesh's bordered band systems: ``gbtrf``, ``gbtrs``).

The Newton-type matrix of an implicit step for y = [χ_0..χ_{N-1}, μ, s] is

    M = [[T, -b, 0], [-cᵀ, σ, 0], [(h/Gp)cᵀ, (h/Gp)j, 1/(γΔt)]],
    T = I/(γΔt) - A (A tridiagonal: ∂χ̇/∂χ), σ = 1/(γΔt) - j (j = ∂μ̇/∂μ),

with b = ∂χ̇/∂μ, c = ∂μ̇/∂χ and Gp = G/p (on a ramp of p, j in the slip row is
j + ṗ/p: the slip rate has no -μṗ/p term). It is solved by block elimination: two
tridiagonal solves with T (w = T⁻¹b once per factorisation, u = T⁻¹r per right side)
and the scalar Schur complement σ - c·w. T is factorised with partial pivoting (the
LAPACK dgttrf/dgttrs algorithm), because inside a shear band ∂S/∂χ > 0 and T loses
diagonal dominance. Written by hand because scipy's LAPACK wrappers cannot be called
from numba-compiled code and a per-stage Python call would dominate small systems.

Uniform states: when χ and the right side are exactly uniform, the exact solution is
uniform too, but a sequential elimination returns cell-to-cell round-off that the
localisation instability amplifies into a spurious band. Such systems
are solved on the invariant uniform subspace instead, so a uniform N-cell run stays
bitwise uniform and equals the homogeneous model.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import _cache

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

# slots of ``scal``: α and b̄ of the uniform solve, Σc, h/Gp, the uniform Schur complement,
# the uniform flag, the full Schur complement σ - c·w, γΔt, j = ∂μ̇/∂μ
(S_ALPHA, S_BBAR, S_CSUM, S_H_GP, S_SCHUR_UNIFORM, S_UNIFORM, S_SCHUR, S_GDT,
 S_JMU) = range(9)


@nb.njit(cache=True)
def gttrf(dl, d, du, du2, ipiv):
    """LU factorisation with partial pivoting of a tridiagonal matrix, in place.

    Returns the index of the first zero pivot, or -1 if the matrix is regular.
    """
    n = d.size
    for i in range(n - 1):
        du2[i] = 0.0
        if abs(d[i]) >= abs(dl[i]):
            ipiv[i] = i
            if d[i] != 0.0:
                fact = dl[i] / d[i]
                dl[i] = fact
                d[i + 1] -= fact * du[i]
        else:
            ipiv[i] = i + 1
            fact = d[i] / dl[i]
            d[i] = dl[i]
            dl[i] = fact
            temp = du[i]
            du[i] = d[i + 1]
            d[i + 1] = temp - fact * d[i + 1]
            if i < n - 2:
                du2[i] = du[i + 1]
                du[i + 1] = -fact * du[i + 1]
    ipiv[n - 1] = n - 1
    for i in range(n):
        if d[i] == 0.0:
            return i
    return -1


@nb.njit(cache=True)
def gttrs(dl, d, du, du2, ipiv, b):
    """Solve A x = b in place with the factors of ``gttrf``."""
    n = d.size
    for i in range(n - 1):
        ip = ipiv[i]
        temp = b[2 * i + 1 - ip] - dl[i] * b[ip]
        b[i] = b[ip]
        b[i + 1] = temp
    b[n - 1] /= d[n - 1]
    if n > 1:
        b[n - 2] = (b[n - 2] - du[n - 2] * b[n - 1]) / d[n - 2]
    for i in range(n - 3, -1, -1):
        b[i] = (b[i] - du[i] * b[i + 1] - du2[i] * b[i + 2]) / d[i]
    return b


@nb.njit(cache=True)
def _is_uniform(x, n):
    for i in range(1, n):
        if x[i] != x[0]:
            return False
    return True


class BorderedSystem:
    """Factorise once per step, then solve each stage in O(N).

    ``LU`` rows: 0-3 the pivoted tridiagonal factors (dl, d, du, du2), 4 w = T⁻¹b;
    ``ipiv`` the pivots; ``scal`` the scalars (slots ``S_*``).
    """

    def __init__(self, n: int):
        self.n = n
        self.LU = np.empty((5, n))
        self.ipiv = np.empty(n, dtype=np.int64)
        self.scal = np.zeros(9)

    def factor(self, y, J, j_mu, gdt, h_over_Gp, pdot=0.0):
        """Factorise M for the Jacobian rows J and ∂μ̇/∂μ from ``layer.layer_jacobian``.

        Returns the index of a zero pivot (or -1) so the caller can reject the step.
        """
        return _factor(y, J, j_mu, gdt, h_over_Gp, pdot, self.LU, self.ipiv, self.scal)

    def solve(self, rhs, crow, out):
        """out = M⁻¹ rhs."""
        return _solve(rhs, crow, self.LU, self.ipiv, self.scal, out)


@nb.njit(cache=True)
def _factor(y, J, j_mu, gdt, h_over_Gp, pdot, LU, ipiv, scal):
    dl, dd, du, bcol, crow = J[0], J[1], J[2], J[3], J[4]
    fdl, fd, fdu, du2, w = LU[0], LU[1], LU[2], LU[3], LU[4]
    n = fd.size
    inv_gdt = 1.0 / gdt
    for i in range(n):
        fd[i] = inv_gdt - dd[i]
        fdl[i] = -dl[i]
        fdu[i] = -du[i]
    sigma = inv_gdt - j_mu
    csum = 0.0
    for i in range(n):
        csum += crow[i]
    alpha = fd[0] + (fdu[0] if n > 1 else 0.0)
    scal[S_ALPHA] = alpha
    scal[S_BBAR] = bcol[0]
    scal[S_CSUM] = csum
    scal[S_H_GP] = h_over_Gp
    scal[S_SCHUR_UNIFORM] = sigma - csum * bcol[0] / alpha if alpha != 0.0 else 0.0
    scal[S_UNIFORM] = 1.0 if (_is_uniform(y, n) and alpha != 0.0 and scal[S_SCHUR_UNIFORM] != 0.0) else 0.0
    scal[S_GDT] = gdt
    scal[S_JMU] = j_mu + pdot
    bad = gttrf(fdl, fd, fdu, du2, ipiv)
    if bad >= 0:
        return bad
    for i in range(n):
        w[i] = bcol[i]
    gttrs(fdl, fd, fdu, du2, ipiv, w)
    cw = 0.0
    for i in range(n):
        cw += crow[i] * w[i]
    scal[S_SCHUR] = sigma - cw
    if scal[S_SCHUR] == 0.0:
        return n
    return -1


@nb.njit(cache=True)
def _solve(rhs, crow, LU, ipiv, scal, out):
    fdl, fd, fdu, du2, w = LU[0], LU[1], LU[2], LU[3], LU[4]
    n = fd.size
    h_over_Gp, gdt, j_mu = scal[S_H_GP], scal[S_GDT], scal[S_JMU]
    if scal[S_UNIFORM] == 1.0 and _is_uniform(rhs, n):
        alpha, bbar, csum = scal[S_ALPHA], scal[S_BBAR], scal[S_CSUM]
        r = rhs[0]
        ymu = (rhs[n] + csum * r / alpha) / scal[S_SCHUR_UNIFORM]
        x = (r + bbar * ymu) / alpha
        for i in range(n):
            out[i] = x
        cx = csum * x
    else:
        for i in range(n):
            out[i] = rhs[i]
        gttrs(fdl, fd, fdu, du2, ipiv, out[:n])
        cu = 0.0
        for i in range(n):
            cu += crow[i] * out[i]
        ymu = (rhs[n] + cu) / scal[S_SCHUR]
        cx = 0.0
        for i in range(n):
            out[i] += w[i] * ymu
            cx += crow[i] * out[i]
    out[n] = ymu
    out[n + 1] = gdt * (rhs[n + 1] - h_over_Gp * (cx + j_mu * ymu))
    return out


@nb.njit(cache=True)
def gbtrf(kl, ku, AB, ipiv):
    """LU factorisation with partial pivoting of a band matrix, in place (LAPACK's dgbtf2,
    unblocked). AB holds the matrix in LAPACK band storage with kl extra rows for the
    fill-in: A[i, j] at AB[kl + ku + i - j, j], rows 0 … kl - 1 zero on entry. Returns the
    index of the first zero pivot, or -1. Written by hand for the moving mesh's banded
    systems, for the reason given at the top of this module."""
    n = AB.shape[1]
    kv = ku + kl
    ju = 0
    bad = -1
    for j in range(n):
        km = min(kl, n - 1 - j)
        jp = 0
        big = abs(AB[kv, j])
        for r in range(1, km + 1):
            if abs(AB[kv + r, j]) > big:
                big, jp = abs(AB[kv + r, j]), r
        ipiv[j] = j + jp
        if AB[kv + jp, j] == 0.0:
            if bad < 0:
                bad = j
            continue
        ju = max(ju, min(j + ku + jp, n - 1))
        if jp != 0:
            for c in range(j, ju + 1):
                a, b = kv + j + jp - c, kv + j - c
                AB[a, c], AB[b, c] = AB[b, c], AB[a, c]
        piv = 1.0 / AB[kv, j]  # a reciprocal, as dgbtf2 scales
        for r in range(1, km + 1):
            AB[kv + r, j] *= piv
        for c in range(j + 1, ju + 1):
            u = AB[kv + j - c, c]
            if u != 0.0:
                for r in range(1, km + 1):
                    AB[kv + j + r - c, c] -= AB[kv + r, j] * u
    return bad


@nb.njit(cache=True)
def gbtrs(kl, ku, AB, ipiv, b):
    """Solve A x = b in place with the factors of ``gbtrf`` (LAPACK's dgbtrs, no
    transpose)."""
    n = AB.shape[1]
    kv = ku + kl
    for j in range(n - 1):
        lm = min(kl, n - 1 - j)
        p = ipiv[j]
        if p != j:
            b[p], b[j] = b[j], b[p]
        bj = b[j]
        if bj != 0.0:
            for r in range(1, lm + 1):
                b[j + r] -= AB[kv + r, j] * bj
    for j in range(n - 1, -1, -1):
        if b[j] != 0.0:
            b[j] /= AB[kv, j]
            bj = b[j]
            for i in range(max(0, j - kv), j):
                b[i] -= AB[kv + i - j, j] * bj
    return b


_cache.end()
