"""py-pde's explicit adaptive Runge-Kutta on the gouge PDE (``stzfield.pde.GougePDE``,
numba backend), as a reference integrator: explicit, so its steps are bounded by the
stiffness. Each ``step`` is one call of py-pde's adaptive stepper over a fixed interval
of (t_bound - t0)/MACRO (it takes as many internal steps as it needs; its step size
carries over between calls); the state between is interpolated linearly. py-pde carries
[χ, μ] only, so the slip is the exact identity s = ∫v dt - (μp - μ(t0)p(t0))/k + s(t0)
(σ = μp obeys σ̇ = k(v - ṡ); p(t0)/k = h/Gp(t0)).
"""

from __future__ import annotations

from .base import Integrator


MACRO = 20000


class PdeRungeKutta(Integrator):
    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None):
        import pde

        from ..pde import GougePDE

        super().__init__(model, t0, y0, t_bound, rtol, atol)
        self.eq = GougePDE(model)
        lay = model.layout
        self.state = self.eq.make_state(lay.chi(self.y), lay.mu(self.y))
        self.solver = pde.solvers.RungeKuttaSolver(self.eq, backend="numba", adaptive=True,
                                                   tolerance=rtol)
        self.stepper = self.solver.make_stepper(self.state, dt=first_step or 1e-12)
        self.mu0, self.s0, self.t0 = lay.mu(self.y), lay.slip(self.y), self.t
        self.p0, self.h_over_Gp = model.pressure(self.t), model.h / model.G_p  # p0/k

    def step(self):
        dt = min((self.t_bound - self.t0) / MACRO, self.t_bound - self.t)
        steps = self.solver.info.get("steps", 0)
        t = min(self.stepper(self.state, self.t, self.t + dt), self.t_bound)  # py-pde may overshoot by dt_min
        mu = self.state[1].data[0]
        m = self.model
        y = m.layout.pack(self.state[0].data, mu, self.s0 + m.displacement(self.t0, t)
                          - (mu * m.pressure(t) / self.p0 - self.mu0) * self.h_over_Gp)
        self.check(y, t)
        self.t_old, self.y_old, self.t, self.y = self.t, self.y, t, y
        new = self.solver.info.get("steps", 0) - steps
        self.stats["steps"] += new
        self.stats["nfev"] += 6 * new
        self.last_step = self.t - self.t_old

    def interpolate(self, t):
        th = (t - self.t_old) / (self.t - self.t_old) if self.t > self.t_old else 1.0
        return (1 - th) * self.y_old + th * self.y
