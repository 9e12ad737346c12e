"""Localization diagnostics of a plastic-rate profile γ̇pl(z) (computed during a run).

For a profile on N cells of width Δz = h/N, with r = |γ̇pl|:

- ``band_center`` [m]: the r-weighted mean position Σ z r / Σ r (robust to the twin
  maxima at the edges of a hot band; between the bands if there are two).
- ``band_width`` [m]: full width at half maximum of r around that maximum, with linear
  interpolation between cells (the layer thickness h if r never falls to half).
- ``localization_index`` [-]: the smallest fraction of the thickness that carries 90 % of
  the total plastic rate (cells taken in order of decreasing r): 0.9 for uniform flow, ≈ the
  band width over h for one band, → 1/N for a single-cell band.
- ``peak_to_mean`` [-]: max r / mean r (1 for uniform flow).

All four are NaN when the layer does not flow at all (r ≡ 0, a jammed layer at ρ = 0).
"""

from __future__ import annotations

import numpy as np

NAMES = ("band_center", "band_width", "localization_index", "peak_to_mean")
UNITS = {"band_center": "m", "band_width": "m", "localization_index": "1", "peak_to_mean": "1"}


def localization(gpl: np.ndarray, h: float) -> tuple[float, float, float, float]:
    """(band_center, band_width, localization_index, peak_to_mean) of one profile."""
    r = np.abs(np.asarray(gpl, dtype=float))
    n = r.size
    dz = h / n
    peak = r.max()
    if not peak > 0:
        return (np.nan,) * 4
    i = int(np.argmax(r))
    center = float(((np.arange(n) + 0.5) * dz) @ r / r.sum())
    half = 0.5 * peak

    def edge(step):
        j = i
        while 0 <= j + step < n and r[j + step] > half:
            j += step
        if not 0 <= j + step < n:
            return (j + 0.5 + 0.5 * step) * dz  # reaches the wall: the wall bounds it
        # linear interpolation between cell j (> half) and j + step (<= half)
        frac = (r[j] - half) / (r[j] - r[j + step])
        return (j + 0.5 + step * frac) * dz

    width = edge(+1) - edge(-1)
    order = np.sort(r)[::-1]
    cum = np.cumsum(order)
    k = int(np.searchsorted(cum, 0.9 * cum[-1])) + 1
    # fraction of a cell where the 90 % is reached, for a smooth index
    prev = cum[k - 2] if k >= 2 else 0.0
    frac = (0.9 * cum[-1] - prev) / order[k - 1] if order[k - 1] > 0 else 1.0
    index = (k - 1 + frac) / n
    return center, width, index, peak / r.mean()


def localization_series(gamma_pl: np.ndarray, h: float) -> dict[str, np.ndarray]:
    """The four diagnostics for every row (time sample) of gamma_pl [nt × nz]."""
    rows = np.array([localization(g, h) for g in np.atleast_2d(gamma_pl)]).reshape(-1, 4)
    return {name: rows[:, k] for k, name in enumerate(NAMES)}
