"""RODAS4, the default integrator: compiled steps (``stzfield.rodas``), analytic Jacobian,
O(N) bordered solves (``stzfield.linalg``), the shared step-size controller.

The L-stable, stiffly accurate Rosenbrock method of Hairer & Wanner (Solving ODEs II,
§IV.7; coefficients of their rodas.f), order 4 with an embedded order-3 error estimate and
a continuous extension. Each step uses one analytic Jacobian (evaluated once per step, so
a rejected attempt does not repeat it), and per attempt one O(N) factorisation, five
right-side evaluations and six O(N) solves; no Newton iteration can fail to converge. A
one-step method: (t, y, next step size) is its whole state (exact resume).
"""

from __future__ import annotations

import math

import numpy as np

from .. import rodas
from ..errors import SolverError
from ..linalg import BorderedSystem
from .base import Integrator, StepSizeController, where


class Rodas4(Integrator):
    exact_resume = True

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 max_step=np.inf, min_step=1e-18):
        super().__init__(model, t0, y0, t_bound, rtol, atol)
        self.max_step, self.min_step = float(max_step), float(min_step)
        n = model.n
        self.lin = BorderedSystem(n)
        self.k = np.zeros((6, n + 2))
        self.kd = np.zeros((2, n + 2))
        self.f0, self.fu, self.ft, self.fy = (np.empty(n + 2) for _ in range(4))
        self.gy, self.jac = np.empty(n), np.zeros(4)  # jac[3] = 1: they hold (t, y)'s
        self.control = StepSizeController(order=4)
        self.h = first_step if first_step else self._initial_step()

    def _initial_step(self):
        f = self.model.rhs(self.y, t=self.t)
        self.stats["nfev"] += 1
        if not np.all(np.isfinite(f)):
            i = int(np.argmax(~np.isfinite(f)))
            what = f"cell {i}" if i < self.model.n else ("μ" if i == self.model.n else "slip")
            raise SolverError(f"the right side is not finite at t = {self.t:.9g} s ({what}: "
                              f"{f[i]!r}); state at {where(self.model, self.y)}")
        d0 = rodas.error_norm(self.y, self.y, self.y, self.rtol, self.atol, self.model.h)
        d1 = rodas.error_norm(f, self.y, self.y, self.rtol, self.atol, self.model.h)
        h = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        return min(h, self.t_bound - self.t, self.max_step) if self.t_bound > self.t else h

    def _attempt(self, h, t_new, eager):
        """One compiled step of size h: (y_new, error norm) or None if it failed; with
        ``eager`` an accepted one also evaluates the next Jacobian at (t_new, y_new)."""
        m, lin = self.model, self.lin
        y_new = np.empty_like(self.y)
        fresh = self.jac[3] == 1.0
        e = rodas.attempt(self.t, self.y, h, *m.args, self.rtol, self.atol, m.J, self.jac,
                          self.fy, self.gy, lin.LU, lin.ipiv, lin.scal, m.gpl, self.k, self.kd,
                          self.f0, self.fu, self.ft, y_new, t_new, eager)
        st = self.stats
        jacs = (not fresh) + (eager and 0.0 <= e <= 1.0)
        st["njev"] += jacs
        st["nlu"] += 1
        st["nfev"] += (6 if m.time_dependent else 5) + jacs
        st["nsolve"] += 6
        return None if e < 0 else (y_new, e)

    def plastic_rate_now(self):
        """γ̇pl(z) [1/s] at (t, y) if the step has already evaluated it, else None. After
        each accepted step but the last of its segment the next step's Jacobian is
        evaluated at once (it is needed anyway), and with it γ̇pl."""
        return self.gy if self.jac[3] == 1.0 else None

    def step(self):
        h = min(self.h, self.max_step)
        rejected = False
        control = self.control
        while True:
            last = self.t + h >= self.t_bound or self.t_bound - (self.t + h) < 1e-3 * h
            if last:
                h = self.t_bound - self.t
            if not h >= self.min_step * max(1.0, abs(self.t)):  # also catches NaN
                self.collapsed(h)
            res = self._attempt(h, self.t_bound if last else self.t + h, not last)
            if res is None or not math.isfinite(res[1]):  # a failed or non-finite attempt
                self.stats["rejected"] += 1
                h = control.after_failure(h)
                rejected = True
                continue
            y_new, e = res
            if e <= 1.0:
                break
            self.stats["rejected"] += 1
            h = control.after_rejection(h, e)
            rejected = True
        self.t_old, self.y_old = self.t, self.y
        # t + (t_bound - t) can miss t_bound by an ulp, leaving a last step of one ulp
        self.t, self.y = self.t_bound if last else self.t + h, y_new
        self.h = control.after_accept(h, e, rejected)
        self.stats["steps"] += 1
        self.last_step = h

    def collapsed(self, h):
        """SolverError: the step size h fell below ``min_step`` at (t, y)."""
        raise SolverError(f"step size collapsed to {h:.3g} s at t = {self.t:.9g} s; last state "
                          f"at {where(self.model, self.y)}. Try a smaller solver.rtol or "
                          "another solver.method.")

    @property
    def next_step(self) -> float:
        return self.h

    def interpolate(self, t):
        """State at t within the last step (continuous extension of RODAS4)."""
        dt = self.t - self.t_old
        if dt == 0.0:
            return self.y.copy()
        th = (t - self.t_old) / dt
        th1 = 1.0 - th
        return th1 * self.y_old + th * (self.y + th1 * (self.kd[0] + th * self.kd[1]))

    def mu_cubic(self):
        """μ(θ) = c0 + c1 θ + c2 θ² + c3 θ³ of the continuous extension on the last step."""
        mu = self.model.layout.mu
        m0, m1 = mu(self.y_old), mu(self.y)
        a, b = mu(self.kd[0]), mu(self.kd[1])
        return m0, (m1 - m0) + a, b - a, -b
