"""Initial compactivity profiles χ(z, 0), evaluated at cell centres.

- uniform:   χ0
- gaussian:  χ0 + A exp(-(z - zc)²/(2w²))
- step:      χ0 for z < zc, χ0 + A for z ≥ zc
- cosine:    χ0 + A cos(mπz/h), m = initial.mode: one no-flux mode of the layer (m = 0:
             a uniform shift), the perturbation of a linear stability check (``stability``)
- noise:     χ0 + δχ(z), a seeded Gaussian random field with correlation length λ: a
             sum of the no-flux cosine modes cos(kπz/h), k = 1 … K = ⌈6h/(πλ)⌉, with
             random normal amplitudes weighted by exp(-(kπλ)²/(4h²)) (a Gaussian
             spectrum), scaled to RMS A. The modes do not depend on the grid, so a seed
             gives the same field on every N (needed for grid convergence). At the cell
             centres the sum is one DCT (modes above N folded onto their aliases), so
             it costs O(K + N log N), not O(K N).
- table:     linear interpolation of a text file with columns z [m], χ.

Every profile is checked on the scene's grid: χ > 0 everywhere, a table covers the
cell centres within [0, h], a gaussian seed is not lost between cell centres, a step lies
between the first and last cell centre, a cosine's mode is below grid.n (m ≥ n is lost or
aliased to a lower mode at the centres), and a single cell (grid.n = 1) takes no profile
but a uniform one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .layout import Layout
from .scene import SCHEMA, Scene, SceneError


MAX_MODES = 10_000_000


def _noise(n, h, amplitude, corr, seed):
    """The noise field at the n cell centres z_i = (i + ½) h/n."""
    kmax = max(1, int(np.ceil(6 * h / (np.pi * corr))))
    if kmax > MAX_MODES:
        raise SceneError(f"scene key 'initial.correlation_length' = {corr!r} m: the noise would "
                         f"need {kmax:.3g} modes; it must be >= {6 * h / (np.pi * MAX_MODES):.3g} m "
                         f"(6 h/(π·{MAX_MODES:.0e}) for loading.h = {h!r} m)")
    from scipy.fft import dct

    k = np.arange(1, kmax + 1)
    rng = np.random.default_rng(seed)
    # the Gaussian spectrum relative to its first mode (the RMS scaling below removes any
    # common factor), so that λ >> h does not underflow every weight to 0
    a = rng.standard_normal(kmax) * np.exp(-((k * k - 1.0) * (np.pi * corr / h) ** 2) / 4)
    # cos(πk(2i+1)/(2n)) has period 4n in k; fold each mode onto index 0..n-1 with its sign
    r = k % (4 * n)
    idx = np.select([r < n, r < 2 * n, r < 3 * n], [r, 2 * n - r, r - 2 * n], 4 * n - r)
    sign = np.select([r < n, r < 2 * n, r < 3 * n], [1.0, -1.0, -1.0], 1.0)
    zero = (r == n) | (r == 3 * n)  # cos(π(i + ½)) = 0
    sign[zero], idx[zero] = 0.0, 0
    c = np.zeros(n)
    np.add.at(c, idx, sign * a)
    c[1:] *= 0.5  # scipy's DCT-III: y_i = c_0 + 2 Σ_k c_k cos(πk(2i+1)/(2n))
    field = dct(c, type=3)
    # RMS of Σ a_k cos(kπz/h) over [0, h] is sqrt(Σ a_k² / 2): exact, grid independent
    return amplitude * field / np.sqrt(0.5 * np.sum(a**2))


def interpolate_table(path, key, z, quantity, nonneg=False, h=None):
    """Linear interpolation at z of a two-column text table (z [m], quantity) named by the
    scene key ``key``; SceneError if it is unreadable, too short, not finite, z not
    strictly increasing, (``nonneg``) a negative value, or (with the thickness ``h``) z
    outside [0, h] or not covering the cell centres (no silent clamping)."""
    import warnings

    path = Path(path)
    if path.exists() and not path.is_file():
        raise SceneError(f"scene key '{key}' = {str(path)!r}: not a regular file (a pipe or a "
                         "device)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: reported below, not warned
            data = np.loadtxt(path, ndmin=2, encoding="utf-8-sig")  # a BOM is not data
    except (OSError, ValueError) as err:
        raise SceneError(f"scene key '{key}' = {str(path)!r}: cannot read a two-column table "
                         f"of z [m], {quantity} ({err})") from None
    if data.shape[1] != 2 or data.shape[0] < 2 or not np.all(np.isfinite(data)) \
            or np.any(np.diff(data[:, 0]) <= 0) or (nonneg and np.any(data[:, 1] < 0)):
        raise SceneError(f"scene key '{key}' = {str(path)!r}: needs >= 2 rows of two finite "
                         f"columns z [m], {quantity}, with z strictly increasing"
                         + (f" and {quantity} >= 0" if nonneg else ""))
    zt = data[:, 0]
    if h is not None:
        tol = 1e-9 * h
        hint = ""
        if zt.max() > h * (1 + 1e-9) and zt.max() / 1e3 <= h * (1 + 1e-9):
            hint = "; is the table in mm? z must be in metres"
        if zt.min() < -tol or zt.max() > h + tol:
            raise SceneError(f"scene key '{key}' = {str(path)!r}: z runs from {zt.min():.6g} to "
                             f"{zt.max():.6g} m, outside the layer [0, loading.h = {h:.6g} m]{hint}")
        if zt.min() > z[0] + tol or zt.max() < z[-1] - tol:
            raise SceneError(f"scene key '{key}' = {str(path)!r}: z covers only {zt.min():.6g} to "
                             f"{zt.max():.6g} m; it must cover the cell centres {z[0]:.6g} to "
                             f"{z[-1]:.6g} m (no extrapolation)")
    return np.interp(z, zt, data[:, 1])


def initial_chi(scene: Scene) -> np.ndarray:
    """χ(z, 0) at the cell centres of the scene's grid; raises SceneError if not > 0."""
    lay = Layout.of(scene)
    n, h, z = lay.n, lay.h, lay.z
    chi0, A, zc = scene["initial.chi"], scene["initial.amplitude"], scene["initial.center"]
    kind = scene["initial.profile"]
    if kind == "uniform":
        chi = np.full(n, chi0)
    elif kind == "gaussian":
        w = scene["initial.width"]
        with np.errstate(divide="ignore", over="ignore", under="ignore"):  # a width of 1e-300 m
            bump = np.exp(-((z - zc) ** 2) / (2 * w ** 2))
        if A != 0 and bump.max() < 0.5:
            raise SceneError(f"scene key 'initial.width' = {w!r} m: the gaussian seed at "
                             f"initial.center = {zc!r} m falls between cell centres (the grid sees "
                             f"{bump.max():.2g} of its peak); widen it or refine grid.n = {n}")
        chi = chi0 + A * bump
    elif kind == "step":
        if A != 0 and not z[0] < zc <= z[-1]:
            raise SceneError(f"scene key 'initial.center' = {zc!r} m: the step leaves every cell "
                             f"centre ({z[0]:.6g} to {z[-1]:.6g} m) on one side, so the grid sees "
                             f"a uniform layer; put it between them or refine grid.n = {n}")
        chi = np.where(z >= zc, chi0 + A, chi0)
    elif kind == "cosine":
        m = scene["initial.mode"]
        if A != 0 and m >= n:
            raise SceneError(f"scene key 'initial.mode' = {m!r}: on grid.n = {n} cells a cosine "
                             f"of mode {m} is {'lost' if m % (2 * n) == n else 'aliased'} (the cell "
                             f"centres show {'nothing' if m % (2 * n) == n else 'a lower mode'}); "
                             f"it needs grid.n > {m}")
        chi = chi0 + A * np.cos(m * np.pi * z / h)
    elif kind == "noise":
        chi = chi0 + _noise(n, h, A, scene["initial.correlation_length"], scene["initial.seed"])
    else:
        chi = interpolate_table(scene["initial.table"], "initial.table", z, "χ", h=h)
        key = SCHEMA["initial.chi"]
        if not np.all(np.vectorize(key.check)(chi)):
            raise SceneError(f"scene key 'initial.table' = {scene['initial.table']!r}: χ must be "
                             f"{key.allowed} (as initial.chi); it runs from {chi.min():.4g} to "
                             f"{chi.max():.4g}")
    if not np.all(chi > 0):
        i = int(np.argmin(chi))
        raise SceneError(f"initial profile '{kind}' gives χ = {chi[i]:.4g} <= 0 at z = {z[i]:.4g} m;"
                         " χ(z, 0) must be > 0 everywhere (check initial.amplitude)")
    if n == 1 and kind in ("gaussian", "noise", "table") and (A != 0 or kind == "table"):
        raise SceneError(f"scene key 'initial.profile' = {kind!r} on grid.n = 1: one cell holds "
                         "one χ, so the profile would enter as its value at the layer's centre; "
                         "use initial.profile = 'uniform' (initial.chi) or grid.n >= 2")
    return chi
