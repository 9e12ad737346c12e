"""scipy's BDF, Radau and LSODA stepped directly (never restarted).

BDF and Radau get the analytic Jacobian as a sparse matrix (its pattern: the tridiagonal
χ block, the μ column, the μ and slip rows); LSODA accepts only dense or banded Jacobians
and estimates its own by finite differences. Multistep history is not exposed, so a
resumed run restarts these methods (it agrees with an uninterrupted one to tolerance).
"""

from __future__ import annotations

import numpy as np

from ..errors import SolverError
from ..layer import jacobian_pattern
from .base import Integrator, where


class ScipyIntegrator(Integrator):
    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 method="BDF"):
        import scipy.integrate as si
        import scipy.sparse as sp

        super().__init__(model, t0, y0, t_bound, rtol, atol)
        n = model.n
        rc = jacobian_pattern(n)
        f = np.empty(n + 2)

        def fun(t, y):
            return model.rhs(y, t=t).copy()

        def jac(t, y):
            return sp.csc_matrix((model.jacobian_values(y, f, t), rc), shape=(n + 2, n + 2))

        cls = {"BDF": si.BDF, "Radau": si.Radau, "LSODA": si.LSODA}[method]
        options = {"jac": jac} if method != "LSODA" else {}
        self._s = cls(fun, t0, self.y.copy(), t_bound, rtol=rtol, atol=model.atol_vector(atol),
                      first_step=first_step, vectorized=False, **options)
        self._dense = None

    def step(self):
        s = self._s
        t_prev, y_prev = s.t, s.y.copy()
        # scipy's own arithmetic may meet inf on a trial it then rejects (BDF's difference
        # table: inf - inf); that is its business, not a warning or an error for the user.
        # What it accepts is checked below (``check``: finite, χ > 0).
        with np.errstate(all="ignore"):
            msg = s.step()
        if s.status == "failed":
            raise SolverError(f"scipy {self.name} failed at t = {s.t:.9g} s: {msg}; last state "
                              f"at {where(self.model, y_prev)}")
        self.check(s.y, s.t)
        self.t_old, self.y_old = t_prev, y_prev
        self.t, self.y = s.t, s.y.copy()
        self._dense = s.dense_output()
        self.stats.update(steps=self.stats["steps"] + 1, nfev=s.nfev, njev=s.njev, nlu=s.nlu)
        self.last_step = self.t - self.t_old

    def interpolate(self, t):
        return self._dense(t) if self._dense is not None else self.y.copy()
