"""Vibration intensity ρ(z, t) = ρ_w f(z) g(t) and χ̃(ρ) (paper eq. 5; the depth
profile and the schedule are stzfield's extension).

Profiles f(z) (cell centres): uniform 1; bottom e^{-z/L} (vibration enters at z = 0); top
e^{-(h-z)/L}; both e^{-z/L} + e^{-(h-z)/L} (the two walls' intensities add); table:
linear interpolation of a file z [m], f. Schedules g(t): always 1; windows 1 inside
[t_on, t_off) and 0 outside; ramp piecewise linear through [t, g] points (constant
beyond the ends); steps g_i from t_i to t_{i+1} (0 before the first point).

``breaks`` are the times where g(t) switches or has a kink: the solver stops there and
restarts, so it never steps across a switch. Between breaks g is linear in t
(``segment``): constant, except on ramps, where the right side depends on t and the
integrator adds ∂f/∂t terms.

χ̃(ρ): a constant, or monotone cubic (PCHIP) interpolation of a [ρ, χ̃] table in log ρ,
constant beyond the table's ends. The paper gives χ̃(ρ) only as a curve (its Fig. 2):
whatever is used is an assumption of the scene.
"""

from __future__ import annotations


import numpy as np

from .layout import Layout
from .profiles import interpolate_table
from .scene import Scene


class Vibration:
    """ρ(z, t) and 1/χ̃(ρ(z, t)) for one scene."""

    def __init__(self, scene: Scene):
        self.enabled = scene["effects.vibration.enabled"]
        h = scene["loading.h"]
        self.z = Layout.of(scene).z
        self.rho_w = scene["effects.vibration.rho"] if self.enabled else 0.0
        self.profile = self._profile(scene, h)
        self.schedule = scene["effects.vibration.schedule"]
        self.windows = np.array(scene["effects.vibration.windows"]).reshape(-1, 2)
        self.points = np.array(scene["effects.vibration.points"]).reshape(-1, 2)
        table = scene["effects.vibration.chi_tilde_table"]
        self.chi_tilde_const = scene["effects.vibration.chi_tilde"]
        self._chi_tilde = None
        if table:
            from scipy.interpolate import PchipInterpolator

            tab = self.table = np.array(table)
            self._log_rho = np.log(tab[:, 0])
            self._chi_tilde = PchipInterpolator(self._log_rho, tab[:, 1], extrapolate=False)

    def _profile(self, scene, h):
        with np.errstate(over="ignore", under="ignore"):  # L far below the cell size: f = 0
            return self._profile_values(scene, h)

    def _profile_values(self, scene, h):
        kind, L, z = scene["effects.vibration.profile"], scene["effects.vibration.length"], self.z
        if kind == "uniform":
            return np.ones_like(z)
        if kind == "bottom":
            return np.exp(-z / L)
        if kind == "top":
            return np.exp(-(h - z) / L)
        if kind == "both":
            return np.exp(-z / L) + np.exp(-(h - z) / L)
        return interpolate_table(scene["effects.vibration.profile_table"],
                                 "effects.vibration.profile_table", z, "f", nonneg=True, h=h)

    def g(self, t: float) -> float:
        """Schedule value g(t) (right-continuous at switches)."""
        if self.schedule == "always":
            return 1.0
        if self.schedule == "windows":
            return float(np.any((self.windows[:, 0] <= t) & (t < self.windows[:, 1])))
        tp, gp = self.points[:, 0], self.points[:, 1]
        if self.schedule == "ramp":
            return float(np.interp(t, tp, gp))
        i = np.searchsorted(tp, t, side="right") - 1
        return float(gp[i]) if i >= 0 else 0.0

    def breaks(self, t0: float, t1: float) -> list[float]:
        """Switching (or kink) times of g strictly inside (t0, t1)."""
        if self.schedule == "always" or self.rho_w == 0:
            times = []
        elif self.schedule == "windows":
            times = self.windows.ravel().tolist()
        else:
            times = self.points[:, 0].tolist()
        return sorted({t for t in times if t0 < t < t1})

    def segment(self, t: float) -> tuple[float, float, float]:
        """(t_ref, g0, g1) with g(s) = g0 + g1 (s - t_ref) on the segment that starts at
        t (g1 ≠ 0 only inside a ramp)."""
        if self.schedule == "ramp" and self.rho_w != 0:
            tp, gp = self.points[:, 0], self.points[:, 1]
            i = np.searchsorted(tp, t, side="right") - 1
            if 0 <= i < len(tp) - 1 and gp[i] != gp[i + 1]:
                return float(tp[i]), float(gp[i]), float((gp[i + 1] - gp[i]) / (tp[i + 1] - tp[i]))
        return t, self.g(t), 0.0

    @property
    def chi_tilde(self):
        """χ̃ for ``layer.LayerModel``: the constant, or the [[ρ, χ̃], ...] table."""
        return self.table if self._chi_tilde is not None else self.chi_tilde_const

    def rho(self, t: float) -> np.ndarray:
        """ρ(z, t) at the cell centres [-]."""
        return self.rho_w * self.profile * self.g(t)

    def inv_chi_tilde(self, rho: np.ndarray) -> np.ndarray:
        """1/χ̃(ρ) per cell (where ρ = 0 the vibration term vanishes whatever χ̃ is)."""
        if self._chi_tilde is None:
            return np.full(rho.shape, 1.0 / self.chi_tilde_const)
        logr = np.log(np.maximum(rho, 1e-300))
        chi = self._chi_tilde(np.clip(logr, self._log_rho[0], self._log_rho[-1]))
        return 1.0 / chi
