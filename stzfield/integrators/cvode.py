"""SUNDIALS CVODE (BDF, through scikit-sundae) stepped one internal step at a time.

The OpenMP runtime bundled with scikit-sundae spins its idle threads: with another
process busy on a 2-core machine a 6 ms band run (N = 256, cvode-sparse) took 3-4 s
against 1.5-1.9 s with one thread.
So OMP_NUM_THREADS is set to 1 where unset before scikit-sundae is first imported;
set it yourself before importing sksundae to choose otherwise.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from ..errors import SolverError
from ..layer import jacobian_pattern
from ..linalg import BorderedSystem
from .base import Integrator, where


class CvodeIntegrator(Integrator):
    """SUNDIALS CVODE (BDF, through scikit-sundae) stepped one internal step at a time.

    ``linsolver='gmres'`` (default) uses GMRES preconditioned by the exact O(N) bordered
    solve of I - γJ (``linalg.BorderedSystem`` with the analytic Jacobian), so each
    Krylov solve converges in about one iteration; ``'sparse'`` gives CVODE the analytic
    Jacobian in CSC form for SuperLU_MT; ``'dense'`` the dense analytic Jacobian.
    """

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 linsolver="gmres"):
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        import sksundae as sun

        super().__init__(model, t0, y0, t_bound, rtol, atol)
        n = model.n
        m = n + 2
        atol_vec = model.atol_vector(atol)
        f_buf = np.empty(m)
        lin = BorderedSystem(n)
        stats = self.stats

        def rhsfn(t, y, yp):
            model.rhs(np.asarray(y), f_buf, t)
            yp[:] = f_buf
            stats["nfev"] += 1

        opts = dict(method="BDF", rtol=rtol, atol=atol_vec, max_num_steps=10**9,
                    first_step=first_step or 0.0, max_step=0.0)
        if linsolver == "gmres":
            def setup(t, y, yp, jok, jnew, gamma):
                y = np.asarray(y).copy()
                J, j_mu = model.jacobian(y, f_buf, t)
                lin.factor(y, J, j_mu, gamma, model.h / model.G_p, model.pdot)
                self._crow = J[4]
                jnew[0] = 1
                stats["njev"] += 1
                stats["nlu"] += 1

            def solve(t, y, yp, rvec, zvec, gamma, delta, lr):
                out = lin.solve(np.asarray(rvec).copy(), self._crow, np.empty(m))
                zvec[:] = out / gamma  # P = I - γJ = γ (I/γ - J)
                stats["nsolve"] += 1

            opts.update(linsolver="gmres", krylov_dim=5,
                        precond=sun.cvode.CVODEPrecond(setup, solve, side="left"))
        else:
            rows, cols = jacobian_pattern(n)
            order = np.lexsort((rows, cols))  # CSC: by column, then row
            sparsity = np.zeros((m, m))
            sparsity[rows, cols] = 1

            def jacfn(t, y, yp, JJ):
                vals = model.jacobian_values(np.asarray(y).copy(), f_buf, t)
                stats["njev"] += 1
                if linsolver == "sparse":
                    JJ[:] = vals[order]
                else:
                    JJ[:, :] = 0.0
                    JJ[rows, cols] = vals

            opts.update(linsolver=linsolver, jacfn=jacfn,
                        **({"sparsity": sparsity} if linsolver == "sparse" else {}))
        with warnings.catch_warnings():  # scikit-sundae warns that a sparsity pattern given
            # with jacfn does not drive a finite-difference Jacobian: none is wanted, and its
            # sparse solver still takes its structure from the pattern
            warnings.filterwarnings("ignore", "Custom sparse Jacobian approximation",
                                    UserWarning)
            self._s = sun.cvode.CVODE(rhsfn, **opts)
        self._s.init_step(t0, self.y.copy())
        self.f = self._rate(self.t, self.y)

    def step(self):
        res = self._s.step(self.t_bound, method="onestep", tstop=self.t_bound)
        if not res.success:
            raise SolverError(f"CVODE failed at t = {self.t:.9g} s: {res.message}; last state at "
                              f"{where(self.model, self.y)}")
        self.t_old, self.y_old, self.f_old = self.t, self.y, self.f
        self.t, self.y = float(np.ravel(res.t)[-1]), np.array(res.y).reshape(-1, self.y.size)[-1]
        self.check(self.y, self.t)
        self.f = self._rate(self.t, self.y)
        self.stats["steps"] += 1
        self.last_step = self.t - self.t_old

    def _rate(self, t, y):
        self.stats["nfev"] += 1
        return self.model.rhs(np.ascontiguousarray(y, dtype=float), t=t).copy()

    def interpolate(self, t):
        """Cubic Hermite interpolation on the last step from the states and rates at its
        ends (CVODE's own interpolant is not exposed step by step without moving the
        solver; a linear one is exact for μ only under constant loading while jammed)."""
        dt = self.t - self.t_old
        if dt <= 0.0:
            return self.y.copy()
        th = (t - self.t_old) / dt
        h00, h10 = (1 + 2 * th) * (1 - th) ** 2, th * (1 - th) ** 2
        h01, h11 = th * th * (3 - 2 * th), th * th * (th - 1)
        out = h00 * self.y_old + h10 * dt * self.f_old + h01 * self.y + h11 * dt * self.f
        n = self.model.n
        bad = ~(out[:n] > 0.0)  # a stiff end rate that overshoots: linear there
        if bad.any():
            out[:n][bad] = ((1 - th) * self.y_old[:n] + th * self.y[:n])[bad]
        return out
