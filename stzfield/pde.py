"""The gouge layer as a py-pde PDE: χ(z) and the uniform μ on one grid.

On a refined layout the py-pde grid is the index space of the cells (``layout``).
py-pde has no scalar ODE variable beside a field (py-pde issue #533), so μ is carried
as a uniform ScalarField in the collection [χ, μ]; its rate is the same in every cell,
so it stays uniform under any py-pde solver. stzfield's own integrators work on the
reduced vector [χ_0..χ_{N-1}, μ, s] instead (``layer``), and ``STZSolver`` plugs them
into py-pde's controller, trackers and progress bar.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import pde
from pde.solvers.base import SolverBase

from .layer import DIFFUSION, LayerModel, layer_rhs
from .terms import numpy_local_rate


class GougePDE(pde.PDEBase):
    """∂χ/∂t = S(μ, χ, ρ) + ∂z(D ∂zχ),  dμ/dt = (G/p)(v/h - ⟨γ̇pl⟩) (``layer``).

    ``evolution_rate`` is a plain numpy evaluation of the paper's equations
    (``terms.numpy_local_rate``, the reference); the numba backend compiles
    ``layer.layer_rhs``.
    """

    check_implementation = False

    def __init__(self, model: LayerModel):
        super().__init__()
        self.model = model
        self.grid = model.layout.grid

    def make_state(self, chi, mu) -> pde.FieldCollection:
        """Initial state [χ(z), μ] as a field collection."""
        chi_f = pde.ScalarField(self.grid, np.broadcast_to(chi, (self.model.n,)), label="χ")
        mu_f = pde.ScalarField(self.grid, mu, label="μ")
        return pde.FieldCollection([chi_f, mu_f])

    def evolution_rate(self, state, t=0):
        m = self.model
        chi, mu = state[0].data, state[1].data[0]
        m.set_time(t)
        rho = m.rho(t)
        S, gpl = numpy_local_rate(mu, chi, rho, m.inv_chi_tilde_numpy(rho), m.P, m.effects)
        lay = m.layout
        if m.effects & DIFFUSION:
            D = m.D0 + m.ell2 * np.abs(gpl)
            flux = np.r_[0.0, 0.5 * (D[1:] + D[:-1]) * np.diff(chi) / np.diff(lay.z), 0.0]
            S = S + np.diff(flux) / lay.dz
        rate = state.copy()
        rate[0].data[:] = S
        rate[1].data[:] = m.G_p * (m.velocity(t) / m.h - lay.mean(gpl)) - mu * m.pdot
        return rate

    def make_evolution_rate(self, state, backend):
        if getattr(backend, "name", backend) != "numba":
            return super().make_evolution_rate(state, backend)
        P0, C0, prof, X, geo = self.model.args  # numba freezes these as read-only constants
        n = self.model.n

        @nb.njit
        def rhs(data, t):
            P, C = P0.copy(), C0.copy()  # layer_rhs writes τ(p(t)) on a ramp of p
            y = np.empty(n + 2)
            y[:n] = data[0]
            y[n] = data[1][0]
            y[n + 1] = 0.0
            f = np.empty(n + 2)
            gpl = np.empty(n)
            layer_rhs(t, y, P, C, prof, X, geo, f, gpl)
            out = np.empty_like(data)
            out[0] = f[:n]
            out[1] = f[n]
            return out

        return rhs


class STZSolver(SolverBase):
    """Drives one of stzfield's integrators (``integrators``) under py-pde's controller.

    The integrator steps freely across tracker interrupts (its step size and history
    survive them); the py-pde state at an interrupt is the integrator's continuous
    extension, so results do not depend on tracker intervals. ``on_step(integ)`` is
    called after every accepted step (event-resolving output).
    """

    name = "stzfield"

    def __init__(self, pde_, *, integrator, on_step=None, backend="numpy"):
        super().__init__(pde_, backend=backend)
        self.integrator = integrator
        self.on_step = on_step

    def make_stepper(self, state, dt=None):
        from .integrators.base import integrate

        integ, lay = self.integrator, self.pde.model.layout
        self.info.update(dt_adaptive=True, steps=0, stochastic=False, dt=None,
                         method=getattr(integ, "name", type(integ).__name__))

        def stepper(state, t_start, t_end):
            integrate(integ, self.on_step, until=t_end)
            y = integ.interpolate(t_end) if integ.t > t_end else integ.y
            state[0].data[:] = lay.chi(y)
            state[1].data[:] = lay.mu(y)
            self.info["steps"] = integ.stats["steps"]
            return t_end

        return stepper
