"""The state vector and the cells across the layer: one home for both.

    y = [χ_0 … χ_{N-1}, μ, s]      χ_i [-] cell averages, μ [-] shared by the layer, s [m]

The cells are those of a py-pde ``CartesianGrid`` on [0, h] (no-flux walls), so the cell
centres z_i [m] and widths come from py-pde, and py-pde's fields, operators and plots
see the same layer. The compiled kernels index y directly (``layer``, ``rodas``,
``linalg``: μ at N, s at N + 1); Python code uses the views below.
"""

from __future__ import annotations

import numpy as np


class Layout:
    def __init__(self, n: int, h: float):
        import pde

        self.n, self.h = int(n), float(h)
        self.grid = pde.CartesianGrid([[0.0, self.h]], self.n, periodic=False)
        self.z = self.grid.axes_coords[0]  # cell centres [m]
        self.dz = float(self.grid.discretization[0])  # cell width [m]
        self.size = self.n + 2

    @classmethod
    def of(cls, scene) -> "Layout":
        return cls(scene["grid.n"], scene["loading.h"])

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
