"""The load-point velocity v(t) [m/s], the normal stress p(t) [Pa] and the loading
stiffness k [Pa/m] (stzfield's extension of the paper's constant loading, eq. 3:
ṡ = k (v(t) - h⟨γ̇pl⟩), k = G/h there).

Normal stress (``loading.p_schedule``): constant, steps or a piecewise-linear ramp. The
shear stress σ = μp obeys σ̇ = k (v - h⟨γ̇pl⟩) whatever p does, so σ is continuous: at a
step μ is multiplied by p(t⁻)/p(t); on a ramp μ̇ = (k h/p)(v/h - ⟨γ̇pl⟩) - μ ṗ/p. τ =
a√(ρ_g/p) follows p (on a ramp the kernels evaluate τ(p(t)) at every t, ``layer``).

Schedules (``loading.schedule``): constant, v = loading.v; steps, loading.v until the first
point, then v_i from t_i until the next point (a hold is v = 0, a creep a small v); ramp,
piecewise linear from (0, loading.v) through the points, constant after the last. On top,
an optional sinusoid A sin(2π t / T_osc). As for the vibration schedule, the switching
and kink times are ``breaks``: the integrator stops there and restarts, so it never steps
across a jump of v; between breaks v = v0 + v1 (t - t_ref) (+ the sinusoid), and the
right side depends on t only on ramps and with a sinusoid.
"""

from __future__ import annotations

import math

import numpy as np

from .scene import Scene


def stiffness(scene: Scene) -> float:
    """The loading stiffness k [Pa/m]: loading.stiffness, or G/h (the paper's) where it is 0."""
    k = scene["loading.stiffness"]
    return k if k > 0 else scene["material.G"] / scene["loading.h"]


def stiffness_h(scene: Scene) -> float:
    """k h [Pa] of μ̇ = (k h/p)(v/h - ⟨γ̇pl⟩): G itself where loading.stiffness is 0 (not
    (G/h)·h, which differs from G in the last bit)."""
    k = scene["loading.stiffness"]
    return k * scene["loading.h"] if k > 0 else scene["material.G"]


class Loading:
    """v(t) and k of one scene."""

    def __init__(self, scene: Scene):
        self.v0 = scene["loading.v"]
        self.schedule = scene["loading.schedule"]
        pts = np.array(scene["loading.points"], dtype=float).reshape(-1, 2)
        self.t_pts, self.v_pts = pts[:, 0], pts[:, 1]
        self.amplitude = scene["loading.oscillation_amplitude"]
        self.omega = 2.0 * math.pi / scene["loading.oscillation_period"]
        self.stiffness = stiffness(scene)
        self.p0 = scene["loading.p"]
        self.p_schedule = scene["loading.p_schedule"]
        pp = np.array(scene["loading.p_points"] if self.p_schedule != "constant"
                      else [], dtype=float).reshape(-1, 2)
        self.tp, self.pp = pp[:, 0], pp[:, 1]

    def p(self, t: float) -> float:
        """Normal stress p(t) [Pa], right-continuous at steps."""
        t_ref, p0, p1 = self.p_segment(t)
        return p0 + p1 * (t - t_ref) if p1 else p0

    def p_segment(self, t: float) -> tuple[float, float, float]:
        """(t_ref, p0, p1) [s, Pa, Pa/s] with p(s) = p0 + p1 (s - t_ref) on the segment that
        starts at t."""
        i = np.searchsorted(self.tp, t, side="right") - 1
        if self.p_schedule != "ramp":
            return 0.0, float(self.pp[i]) if i >= 0 else self.p0, 0.0
        tn, pn = np.r_[0.0, self.tp], np.r_[self.p0, self.pp]
        if i + 1 >= len(self.tp):
            return 0.0, float(pn[-1]), 0.0
        return float(tn[i + 1]), float(pn[i + 1]), float((pn[i + 2] - pn[i + 1])
                                                           / (tn[i + 2] - tn[i + 1]))

    def p_jump(self, t: float) -> float:
        """p(t⁻)/p(t) at a normal-stress step at t (1 elsewhere, and on ramps): the factor
        on μ that keeps the shear stress μp continuous."""
        i = np.flatnonzero(self.tp == t)
        if not i.size or self.p_schedule != "steps":
            return 1.0
        before = float(self.pp[i[0] - 1]) if i[0] > 0 else self.p0
        return before / float(self.pp[i[0]])

    def _ramp_nodes(self):
        if self.t_pts.size and self.t_pts[0] == 0.0:
            return self.t_pts, self.v_pts
        return np.r_[0.0, self.t_pts], np.r_[self.v0, self.v_pts]

    def v(self, t: float) -> float:
        """v(t) [m/s], right-continuous at steps."""
        t_ref, v0, v1 = self.segment(t)
        return v0 + v1 * (t - t_ref) + (self.amplitude * math.sin(self.omega * t)
                                        if self.amplitude else 0.0)

    def breaks(self, t0: float, t1: float) -> list[float]:
        """Switching (or kink) times of v and p strictly inside (t0, t1)."""
        times = [] if self.schedule == "constant" else list(self.t_pts)
        return sorted({float(t) for t in (*times, *self.tp) if t0 < t < t1})

    def segment(self, t: float) -> tuple[float, float, float]:
        """(t_ref, v0, v1) with v(s) = v0 + v1 (s - t_ref) (plus the sinusoid) on the segment
        that starts at t."""
        if self.schedule == "constant":
            return 0.0, self.v0, 0.0
        if self.schedule == "steps":
            i = np.searchsorted(self.t_pts, t, side="right") - 1
            return 0.0, float(self.v_pts[i]) if i >= 0 else self.v0, 0.0
        tn, vn = self._ramp_nodes()
        i = np.searchsorted(tn, t, side="right") - 1
        if i >= len(tn) - 1:
            return 0.0, float(vn[-1]), 0.0
        slope = (vn[i + 1] - vn[i]) / (tn[i + 1] - tn[i])
        return float(tn[i]), float(vn[i]), float(slope)

    def max_speed(self) -> float:
        """The largest |v| of the schedule [m/s] (for the output size estimate)."""
        return max([abs(self.v0), *(abs(v) for v in self.v_pts)]) + self.amplitude
