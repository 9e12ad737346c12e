"""Initial compactivity profiles χ(z, 0), evaluated at cell centres.

- uniform:   χ0
- gaussian:  χ0 + A exp(-(z - zc)²/(2w²))
- step:      χ0 for z < zc, χ0 + A for z ≥ zc
- noise:     χ0 + δχ(z), a seeded Gaussian random field with correlation length λ: a
             sum of the no-flux cosine modes cos(kπz/h) with random normal amplitudes
             weighted by exp(-(kπλ)²/(4h²)) (a Gaussian spectrum), scaled to RMS A.
             The modes do not depend on the grid, so a seed gives the same field on
             every N (needed for grid convergence).
- table:     linear interpolation of a text file with columns z [m], χ.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .scene import Scene, SceneError


def _noise(z, h, amplitude, corr, seed):
    kmax = max(1, int(np.ceil(6 * h / (np.pi * corr))))
    k = np.arange(1, kmax + 1)
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(kmax) * np.exp(-((k * np.pi * corr / h) ** 2) / 4)
    field = np.cos(np.pi * np.outer(z, k) / h) @ a
    # RMS of Σ a_k cos(kπz/h) over [0, h] is sqrt(Σ a_k² / 2): exact, grid independent
    return amplitude * field / np.sqrt(0.5 * np.sum(a**2))


def interpolate_table(path, key, z, quantity, nonneg=False):
    """Linear interpolation at z of a two-column text table (z [m], quantity) named by the
    scene key ``key``; SceneError if it is unreadable, too short, not finite, z not
    strictly increasing, or (``nonneg``) a negative value."""
    path = Path(path)
    try:
        data = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as err:
        raise SceneError(f"scene key '{key}' = {str(path)!r}: cannot read a two-column table "
                         f"of z [m], {quantity} ({err})") from None
    if data.shape[1] != 2 or data.shape[0] < 2 or not np.all(np.isfinite(data)) \
            or np.any(np.diff(data[:, 0]) <= 0) or (nonneg and np.any(data[:, 1] < 0)):
        raise SceneError(f"scene key '{key}' = {str(path)!r}: needs >= 2 rows of two finite "
                         f"columns z [m], {quantity}, with z strictly increasing"
                         + (f" and {quantity} >= 0" if nonneg else ""))
    return np.interp(z, data[:, 0], data[:, 1])


def initial_chi(scene: Scene) -> np.ndarray:
    """χ(z, 0) at the cell centres of the scene's grid; raises SceneError if not > 0."""
    n, h = scene["grid.n"], scene["loading.h"]
    z = (np.arange(n) + 0.5) * h / n
    chi0, A, zc = scene["initial.chi"], scene["initial.amplitude"], scene["initial.center"]
    kind = scene["initial.profile"]
    if kind == "uniform":
        chi = np.full(n, chi0)
    elif kind == "gaussian":
        chi = chi0 + A * np.exp(-((z - zc) ** 2) / (2 * scene["initial.width"] ** 2))
    elif kind == "step":
        chi = np.where(z >= zc, chi0 + A, chi0)
    elif kind == "noise":
        chi = chi0 + _noise(z, h, A, scene["initial.correlation_length"], scene["initial.seed"])
    else:
        chi = interpolate_table(scene["initial.table"], "initial.table", z, "χ")
    if not np.all(chi > 0):
        i = int(np.argmin(chi))
        raise SceneError(f"initial profile '{kind}' gives χ = {chi[i]:.4g} <= 0 at z = {z[i]:.4g} m;"
                         " χ(z, 0) must be > 0 everywhere (check initial.amplitude)")
    return chi
