"""Localization diagnostics of a plastic-rate profile γ̇pl(z) (computed during a run).

For a profile on N cells of widths Δz_i (h/N on a uniform grid), with r = |γ̇pl|:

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

import math

import numpy as np

NAMES = ("band_center", "band_width", "localization_index", "peak_to_mean")
UNITS = {"band_center": "m", "band_width": "m", "localization_index": "1", "peak_to_mean": "1"}


def localization(gpl: np.ndarray, h: float, dz=None) -> tuple[float, float, float, float]:
    """(band_center, band_width, localization_index, peak_to_mean) of one profile on cells
    of widths ``dz`` [m] (None: N cells of h/N): every sum weighted by Δz_i, the
    half-maximum edges interpolated linearly between cell centres (a wall bounds an edge
    that reaches it)."""
    r = np.abs(np.asarray(gpl, dtype=float))
    n = r.size
    peak = r.max()
    if not peak > 0:
        return (np.nan,) * 4
    dz = np.full(n, h / n) if dz is None else np.asarray(dz, dtype=float)
    edges = np.r_[0.0, np.cumsum(dz)]
    z = 0.5 * (edges[1:] + edges[:-1])
    w = r * dz
    i = int(np.argmax(r))
    center = float(z @ w / w.sum())
    half = 0.5 * peak

    def edge(step):
        j = i
        while 0 <= j + step < n and r[j + step] > half:
            j += step
        if not 0 <= j + step < n:
            return edges[j + 1] if step > 0 else edges[j]
        frac = (r[j] - half) / (r[j] - r[j + step])
        return z[j] + frac * (z[j + step] - z[j])

    width = edge(+1) - edge(-1)
    order = np.argsort(r)[::-1]
    cum = np.cumsum(w[order])
    k = int(np.searchsorted(cum, 0.9 * cum[-1])) + 1
    # the fraction of the last cell where the 90 % is reached, for a smooth index
    prev = cum[k - 2] if k >= 2 else 0.0
    last = order[k - 1]
    frac = (0.9 * cum[-1] - prev) / w[last] if w[last] > 0 else 1.0
    index = (dz[order[: k - 1]].sum() + frac * dz[last]) / h
    return center, width, index, peak / (w.sum() / h)


def localization_series(gamma_pl: np.ndarray, h: float, dz=None) -> dict[str, np.ndarray]:
    """The four diagnostics of ``localization`` for every row (time sample) of gamma_pl
    [nt × nz], vectorised over the rows (the writer calls it on every flush); ``dz``: the
    cell widths [m], one row for all samples or one per sample (a moving mesh)."""
    G = np.atleast_2d(gamma_pl)
    nt, n = G.shape
    if n == 1:  # one cell: uniform by definition
        flows = np.abs(G[:, 0]) > 0
        one = np.where(flows, 1.0, np.nan)
        return {"band_center": 0.5 * h * one, "band_width": h * one,
                "localization_index": 0.9 * one, "peak_to_mean": one}
    R = np.abs(G.astype(float))
    dz = np.broadcast_to(np.full(n, h / n) if dz is None else np.asarray(dz, dtype=float),
                         (nt, n))
    edges = np.concatenate([np.zeros((nt, 1)), np.cumsum(dz, axis=1)], axis=1)
    z = 0.5 * (edges[:, 1:] + edges[:, :-1])
    rows = np.arange(nt)
    i = np.argmax(R, axis=1)
    peak = R[rows, i]
    flows = peak > 0
    W = R * dz
    wsum = W.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        center = (W * z).sum(axis=1) / wsum  # row by row, the same in any batch (not BLAS)
        half = 0.5 * peak
        col = np.arange(n)
        below = R <= half[:, None]
        # the half-maximum run around the peak ends before the first cell at or below half
        # on either side (or at a wall); its edges are interpolated between cell centres
        first = np.where(below & (col > i[:, None]), col, n).min(axis=1)
        j = np.minimum(first - 1, n - 2)
        frac = (R[rows, j] - half) / (R[rows, j] - R[rows, j + 1])
        right = np.where(first < n, z[rows, j] + frac * (z[rows, j + 1] - z[rows, j]),
                         edges[:, n])
        last = np.where(below & (col < i[:, None]), col, -1).max(axis=1)
        j = np.maximum(last + 1, 1)
        frac = (R[rows, j] - half) / (R[rows, j] - R[rows, j - 1])
        left = np.where(last >= 0, z[rows, j] + frac * (z[rows, j - 1] - z[rows, j]),
                        edges[:, 0])
        order = np.argsort(R, axis=1)[:, ::-1]
        cum = np.cumsum(np.take_along_axis(W, order, axis=1), axis=1)
        target = 0.9 * cum[:, -1]
        k = np.minimum((cum < target[:, None]).sum(axis=1) + 1, n)
        prev = np.where(k >= 2, cum[rows, np.maximum(k - 2, 0)], 0.0)
        lastcell = order[rows, k - 1]
        wl = W[rows, lastcell]
        frac = np.where(wl > 0, (target - prev) / wl, 1.0)
        dz_before = np.cumsum(np.take_along_axis(dz, order, axis=1), axis=1)
        taken = np.where(k >= 2, dz_before[rows, np.maximum(k - 2, 0)], 0.0)
        index = (taken + frac * dz[rows, lastcell]) / h
        p2m = peak / (wsum / h)
    nan = np.full(nt, np.nan)
    return {"band_center": np.where(flows, center, nan),
            "band_width": np.where(flows, right - left, nan),
            "localization_index": np.where(flows, index, nan),
            "peak_to_mean": np.where(flows, p2m, nan)}


# ---------------------------------------------------------------------------------
# Slip events (paper section 3)
# ---------------------------------------------------------------------------------
EVENT_DOC = """Slip events of a run (Lieou et al. 2016, section 3), from t, μ, slip rate and slip.

- stress peak / minimum: a local maximum / minimum of μ(t) whose stress drop to the next
  minimum is at least ``min_drop`` × the largest drop of the run and at least
  ``min_drop_abs`` × max |μ|, so that wiggles are ignored.
- first large slip event: the first stress peak followed by a drop of at least
  ``large_drop`` (default 0.5) × the largest drop of the run; ``clock_advance`` = its time
  in a baseline run minus its time in this run.
- slip phase: from a peak to the following minimum (there the slip rate h⟨γ̇pl⟩ exceeds
  the loading rate v, since μ̇ ∝ v − h⟨γ̇pl⟩); stick phase: from a minimum to the next peak.
  ``slip_duration`` = time from a peak to the following minimum; ``peak_slip_rate`` = the
  largest slip rate in each slip phase; ``slip_distance`` / ``creep_distance`` = slip
  accumulated in each slip / stick phase.
- ``steady_sliding``: the stress varies by less than ``steady_tol`` (relative) over the
  last ``steady_window`` fraction of the run.
- Under a normal-stress schedule events are found on μ p(t)/p(0), the shear stress over the
  initial normal stress (``event_stress``), and peak μ and stress drops are in that unit.
"""


def stress_events(t, mu, min_drop=0.02, min_drop_abs=1e-3):
    """Indices (peaks, minima) alternating peak, minimum, peak, ... of significant events."""
    t, mu = np.asarray(t), np.asarray(mu)
    ext = []  # candidate extrema, alternating max/min, start with a max
    i = 1
    cand = np.flatnonzero(((mu[1:-1] > mu[:-2]) & (mu[1:-1] >= mu[2:]))
                          | ((mu[1:-1] < mu[:-2]) & (mu[1:-1] <= mu[2:]))) + 1
    for i in cand:
        kind = 1 if mu[i] > mu[i - 1] else -1
        if not ext:
            if kind == 1:
                ext.append(i)
            continue
        last = ext[-1]
        last_kind = 1 if len(ext) % 2 == 1 else -1
        if kind == last_kind:  # keep the more extreme of two same-kind candidates
            if (mu[i] - mu[last]) * kind > 0:
                ext[-1] = i
        else:
            ext.append(i)
    if len(ext) < 2:
        return np.array([], int), np.array([], int)
    peaks, mins = np.array(ext[0::2]), np.array(ext[1::2])
    peaks = peaks[: mins.size]
    drops = mu[peaks] - mu[mins]
    if drops.size == 0 or drops.max() <= 0:
        return np.array([], int), np.array([], int)
    keep = (drops >= min_drop * drops.max()) & (drops >= min_drop_abs * np.abs(mu).max())
    return peaks[keep], mins[keep]


def event_stress(d) -> np.ndarray:
    """The series slip events are found on: μ, or, under a normal-stress schedule, the shear
    stress over the initial normal stress μ p(t)/p(0) (μ itself jumps at a step of p)."""
    p = d.get("p")
    if p is None or not np.size(p) or np.all(p == p[0]):
        return d["mu"]
    return d["mu"] * p / p[0]


def slip_events(d, baseline=None, min_drop=0.02, large_drop=0.5, steady_window=0.2,
                steady_tol=1e-3):
    """Event metrics of an output (the dict of ``read_output``); see ``EVENT_DOC``."""
    t, mu, rate, slip = d["t"], event_stress(d), d["slip_rate"], d["slip"]
    peaks, mins = stress_events(t, mu, min_drop)
    out = {"n_events": int(peaks.size), "peak_times": t[peaks], "peak_mu": mu[peaks],
           "min_times": t[mins], "min_mu": mu[mins]}
    out["slip_duration"] = t[mins] - t[peaks]
    out["stress_drop_mu"] = mu[peaks] - mu[mins]
    out["peak_slip_rate"] = np.array([rate[a:b + 1].max() for a, b in zip(peaks, mins)])
    out["slip_distance"] = slip[mins] - slip[peaks]
    out["creep_distance"] = slip[peaks[1:]] - slip[mins[:-1]]
    large = np.flatnonzero(out["stress_drop_mu"] >= large_drop * out["stress_drop_mu"].max()) \
        if peaks.size else []
    out["first_event_time"] = float(t[peaks[large[0]]]) if len(large) else np.nan
    out["first_event_mu"] = float(mu[peaks[large[0]]]) if len(large) else np.nan
    tail = t >= t[-1] - steady_window * (t[-1] - t[0])
    scale = max(abs(mu[tail]).max(), 1e-30)
    out["steady_sliding"] = bool(np.ptp(mu[tail]) / scale < steady_tol)
    if baseline is not None:
        base = baseline if isinstance(baseline, dict) and "first_event_time" in baseline \
            else slip_events(baseline, None, min_drop, large_drop, steady_window, steady_tol)
        out["clock_advance"] = base["first_event_time"] - out["first_event_time"]
    return out


def event_summary(ev) -> dict:
    """Scalar summary of ``slip_events``: counts, means over cycles after the first event."""
    def mean(x):
        x = np.asarray(x)[1:] if len(x) > 1 else np.asarray(x)  # cycles after the first event
        return float(np.mean(x)) if len(x) else np.nan

    return {
        "n_events": ev["n_events"],
        "first_event_time": ev["first_event_time"],
        "first_event_mu": ev["first_event_mu"],
        "clock_advance": ev.get("clock_advance", np.nan),
        "slip_duration": mean(ev["slip_duration"]),
        "peak_slip_rate": mean(ev["peak_slip_rate"]),
        "stress_drop_mu": mean(ev["stress_drop_mu"]),
        "slip_distance": mean(ev["slip_distance"]),
        "creep_distance": float(np.mean(ev["creep_distance"][1:] if len(ev["creep_distance"]) > 1
                                        else ev["creep_distance"])) if len(ev["creep_distance"]) else np.nan,
        "steady_sliding": ev["steady_sliding"],
    }


def first_event(t, mu):
    """The first large slip event of μ sampled on a uniform grid t: its time (the sampled
    peak refined by the parabola through it and its neighbours), peak μ and stress drop
    (``t_event`` [s], ``mu_peak``, ``stress_drop``); NaN without an event."""
    peaks, mins = stress_events(t, mu)
    if peaks.size == 0:
        return dict(t_event=math.nan, mu_peak=math.nan, stress_drop=math.nan)
    drops = mu[peaks] - mu[mins]
    j = int(np.flatnonzero(drops >= 0.5 * drops.max())[0])
    i = peaks[j]
    a, b, c = mu[i - 1], mu[i], mu[i + 1]
    den = a - 2 * b + c
    shift = 0.5 * (a - c) / den if den != 0 else 0.0
    dt = t[1] - t[0]
    return dict(t_event=t[i] + shift * dt, mu_peak=b - 0.25 * (a - c) * shift,
                stress_drop=mu[i] - mu[mins[j]])
