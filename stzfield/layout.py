"""The state vector and the cells across the layer: one home for both.

    y = [χ_0 … χ_{N-1}, μ, s]      χ_i [-] cell averages, μ [-] shared by the layer, s [m]

Cells: N finite volumes on [0, h] with no-flux walls, edges z_{i±1/2}, centres z_i [m],
widths Δz_i [m]. ``grid.spacing = "uniform"`` gives Δz = h/N, the cells of a py-pde
``CartesianGrid`` (py-pde's fields, operators and plots see the same layer).
``"refined"`` maps a uniform ξ = k/N through a smooth stretching z(ξ): the cells inside
the window [grid.refine_from, grid.refine_to] are ``grid.refine_factor`` times narrower
than outside, and the size changes smoothly (over ``grid.refine_ramp``) in between,

    dξ/dz ∝ M(z) = 1 + (r - 1) w(z),  w = ½[tanh((z - a)/δ) - tanh((z - b)/δ)],

so the grid is smooth (the finite-volume scheme keeps its second order once the ramps
span a few cells: neighbouring cells then differ by a few per cent) and nested: the edges
of 2N cells contain those of N (grid convergence and ``accuracy`` compare cell averages
exactly). py-pde has only uniform Cartesian grids, so on a refined layout the py-pde
grid is the index space (cell i at ξ_i); trackers are refused there (``runner``).

The compiled kernels index y directly (``layer``, ``rodas``, ``linalg``: μ at N, s at
N + 1) and take the cell geometry in ``geo`` (rows: Δz_i N/h, and the two face factors
of ``layer``), all exactly 1 on a uniform grid; Python code uses the views below.
"""

from __future__ import annotations

import functools

import numpy as np


def _log_cosh(x):
    ax = np.abs(x)
    return ax + np.log1p(np.exp(-2.0 * ax)) - np.log(2.0)


def refined_edges(n, h, a, b, factor, ramp=0.0) -> np.ndarray:
    """The N + 1 cell edges [m] of the refined grid (module docstring); ramp 0: (b - a)/4."""
    return _refined_edges(int(n), float(h), float(a), float(b), float(factor), float(ramp)).copy()


@functools.lru_cache(maxsize=16)  # a run builds its layout three times (model, profile, ρ(z))
def _refined_edges(n, h, a, b, factor, ramp):
    delta = ramp if ramp > 0 else (b - a) / 4.0

    def W(z):  # ∫_0^z w dz'
        return 0.5 * delta * (_log_cosh((z - a) / delta) - _log_cosh(-a / delta)
                              - _log_cosh((z - b) / delta) + _log_cosh(-b / delta))

    def xi(z):
        return (z + (factor - 1.0) * W(z)) / (h + (factor - 1.0) * W(h))

    target = np.arange(n + 1) / n
    lo, hi = np.zeros(n + 1), np.full(n + 1, float(h))
    with np.errstate(all="ignore"):
        for _ in range(80):  # bisection, a fixed count: each edge depends on its ξ alone
            mid = 0.5 * (lo + hi)  # (so the edges of N cells are exactly among those of 2N)
            below = xi(mid) < target
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    edges = 0.5 * (lo + hi)
    edges[0], edges[-1] = 0.0, h
    return edges


class Layout:
    def __init__(self, n: int, h: float, edges=None):
        self.n, self.h = int(n), float(h)
        self.uniform = edges is None
        if self.uniform:
            u = self.h / self.n  # py-pde's discretize_interval, to the bit (tested)
            self.z = (np.arange(self.n) + 0.5) * u + 0.0  # cell centres [m]
            self.dz = np.full(self.n, u)  # cell widths [m]
            self.edges = np.r_[self.z - 0.5 * self.dz, self.h]
            self.geo = np.ones((3, self.n))
        else:
            self.edges = np.asarray(edges, dtype=float)
            self.z = 0.5 * (self.edges[1:] + self.edges[:-1])
            self.dz = np.diff(self.edges)
            self.geo = self._geometry()
        self.size = self.n + 2

    @property
    def grid(self):
        """The py-pde ``CartesianGrid`` of the cells (their index space on a refined layout);
        built on first use, so runs that do not need py-pde do not import it."""
        if getattr(self, "_grid", None) is None:
            import pde

            self._grid = pde.CartesianGrid([[0.0, self.h]], self.n, periodic=False)
        return self._grid

    def _geometry(self) -> np.ndarray:
        """geo[0] = Δz_i N/h (cell weight in ⟨·⟩); for face k between cells k, k+1 at
        distance d_k = z_{k+1} - z_k: geo[1][k] = (h/N)²/(d_k Δz_k), geo[2][k] =
        (h/N)²/(d_k Δz_{k+1}) (the uniform factor (N/h)² is kept out, as in ``layer``)."""
        n, u = self.n, self.h / self.n
        geo = np.ones((3, n))
        geo[0] = self.dz / u
        d = np.diff(self.z)
        geo[1, : n - 1] = u * u / (d * self.dz[:-1])
        geo[2, : n - 1] = u * u / (d * self.dz[1:])
        return geo

    @classmethod
    def of(cls, scene) -> "Layout":
        n, h = scene["grid.n"], scene["loading.h"]
        if scene["grid.spacing"] != "refined":  # a moving mesh starts from uniform cells
            return cls(n, h)
        edges = refined_edges(n, h, scene["grid.refine_from"], scene["grid.refine_to"],
                              scene["grid.refine_factor"], scene["grid.refine_ramp"])
        with np.errstate(all="ignore"):
            widths = np.diff(edges)
        if not (np.all(np.isfinite(edges)) and widths.min() > 1e-9 * h / n):
            from .errors import SceneError

            raise SceneError(f"scene key 'grid.refine_ramp' = {scene['grid.refine_ramp']!r} m: "
                             "the refined grid gets cells of (nearly) zero width; use 0 (a "
                             "quarter of the window) or a ramp of a few cells")
        return cls(n, h, edges)

    def mean(self, x):
        """The layer average ⟨x⟩ = Σ x_i Δz_i / h of cell values (along the last axis)."""
        if self.uniform:  # np.mean's own sum and division, without its overhead
            return np.add.reduce(x, axis=-1) / self.n
        # row by row the same sum whatever the number of rows (a BLAS matrix product is not)
        return np.add.reduce(np.asarray(x) * self.dz, axis=-1) / self.h

    def chi(self, y):
        """χ(z) [-] of a state (or of each row of a stack of states): a view."""
        return y[..., : self.n]

    def mu(self, y):
        """μ [-]."""
        return y[..., self.n]

    def slip(self, y):
        """slip s [m]."""
        return y[..., self.n + 1]

    def pack(self, chi, mu, slip=0.0) -> np.ndarray:
        """The state vector of χ(z), μ and s."""
        return np.r_[np.broadcast_to(chi, (self.n,)), mu, slip]
