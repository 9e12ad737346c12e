"""Stiff time integrators for the layer system, all with one interface.

- ``Rodas4``: the default. The L-stable, stiffly accurate Rosenbrock method RODAS4
  of Hairer & Wanner (Solving ODEs II, §IV.7; coefficients of their rodas.f), order 4
  with an embedded order-3 error estimate and a continuous extension. Each step uses
  one analytic Jacobian and one O(N) factorisation (``linalg.BorderedSystem``), so a
  step costs about six right-side evaluations and six O(N) solves; no Newton
  iteration can fail to converge. Written here because no library offers a
  Rosenbrock method that accepts a structured (bordered tridiagonal) linear solve.
- ``ScipyIntegrator``: scipy's BDF or Radau driven step by step (never restarted)
  with the analytic sparse Jacobian.
- ``CvodeIntegrator``: SUNDIALS CVODE (scikit-sundae) with the bordered solve as an
  exact preconditioner for GMRES, or with the analytic sparse/dense Jacobian.

An integrator has ``t``, ``y``, ``t_old``, ``step()``, ``interpolate(t)`` on the last
step and ``stats``. A step whose state is non-finite or has χ ≤ 0 is rejected and
retried with a smaller step; if the step size collapses, ``SolverError`` says when and
where in the layer.
"""

from __future__ import annotations

import math
import time

import numpy as np

from . import rodas
from .layer import jacobian_pattern
from .linalg import BorderedSystem


from .errors import SolverError  # noqa: F401  (re-exported: stzfield.solvers.SolverError)


def _error_weights(model, y, y_new, rtol, atol):
    n = model.n
    sc = atol + rtol * np.maximum(np.abs(y), np.abs(y_new))
    sc[n + 1] = atol * model.h + rtol * max(abs(y[n + 1]), abs(y_new[n + 1]))
    return sc


def error_norm(model, err, sc):
    """RMS over χ(z), μ and slip with equal weight for the field and each scalar."""
    n = model.n
    e = err / sc
    return math.sqrt((np.mean(e[:n] ** 2) + e[n] ** 2 + e[n + 1] ** 2) / 3.0)


def _where(model, y):
    """Describe the worst cell of a failed state for error messages."""
    n = model.n
    chi = y[:n]
    bad = ~np.isfinite(chi) | (chi <= 0)
    i = int(np.argmax(bad)) if bad.any() else int(np.argmin(chi))
    z = (i + 0.5) * model.h / n
    return f"cell {i} (z = {z:.4g} m), χ = {chi[i]:.4g}, μ = {y[n]:.4g}"


class Rodas4:
    """Adaptive RODAS4 with analytic Jacobian and O(N) bordered tridiagonal solves."""

    name = "rodas4"

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 max_step=np.inf, min_step=1e-18, time_dependent=False):
        self.model = model
        self.time_dependent = time_dependent
        self.t = self.t_old = float(t0)
        self.y = np.array(y0, dtype=float)
        self.y_old = self.y.copy()
        self.t_bound = float(t_bound)
        self.rtol, self.atol = float(rtol), float(atol)
        self.max_step, self.min_step = float(max_step), float(min_step)
        n = model.n
        self.lin = BorderedSystem(n)
        self.k = np.zeros((6, n + 2))
        self.kd = np.zeros((2, n + 2))
        self.f0 = np.empty(n + 2)
        self.fu = np.empty(n + 2)
        self.stats = {"steps": 0, "rejected": 0, "nfev": 0, "njev": 0, "nlu": 0, "nsolve": 0}
        self.h = first_step if first_step else self._initial_step()

    def _initial_step(self):
        f = self.model.rhs(self.y)
        self.stats["nfev"] += 1
        if not np.all(np.isfinite(f)):
            i = int(np.argmax(~np.isfinite(f)))
            what = f"cell {i}" if i < self.model.n else ("μ" if i == self.model.n else "slip")
            raise SolverError(f"the right side is not finite at t = {self.t:.9g} s ({what}: "
                              f"{f[i]!r}); state at {_where(self.model, self.y)}")
        sc = _error_weights(self.model, self.y, self.y, self.rtol, self.atol)
        d0 = error_norm(self.model, self.y, sc)
        d1 = error_norm(self.model, f, sc)
        h = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        return min(h, self.t_bound - self.t, self.max_step) if self.t_bound > self.t else h

    def _attempt_compiled(self, h):
        """One RODAS4 step in compiled code (``rodas.attempt``): (y_new, error norm) or None."""
        m, lin = self.model, self.lin
        y_new = np.empty_like(self.y)
        e = rodas.attempt(self.y, h, *m.args, self.rtol, self.atol, lin.fdl, lin.fd, lin.fdu,
                          lin.du2, lin.ipiv, lin.w, lin.scal, *m.jac_pieces, m.gpl, self.k,
                          self.kd, self.f0, self.fu, y_new)
        st = self.stats
        st["njev"] += 1
        st["nlu"] += 1
        st["nfev"] += 6
        st["nsolve"] += 6
        return None if e < 0 else (y_new, e)

    def _attempt(self, h):
        """One RODAS4 step of size h from (t, y) for time-dependent forcing (ramps), in
        Python, with stage times and ∂f/∂t terms: (y_new, error norm) or None."""
        model, y, k, lin = self.model, self.y, self.k, self.lin
        n = model.n
        dt_fd = 1e-7 * max(h, 1e-12)  # ∂f/∂t by a forward difference in t
        model.set_time(self.t + dt_fd)
        f_t = model.rhs(y).copy()
        model.set_time(self.t)
        self.stats["nfev"] += 1
        dl, dd, du, bcol, crow, dmu = model.jacobian(y, self.f0)
        f_t = (f_t - self.f0) / dt_fd
        self.f0 += (h * rodas.D[0]) * f_t
        self.stats["njev"] += 1
        self.stats["nfev"] += 1
        self.stats["nlu"] += 1
        if lin.factor(y, dl, dd, du, bcol, crow, dmu, rodas.GAMMA * h, model.h / model.G_p) >= 0:
            return None
        lin.solve(self.f0, crow, k[0])
        u = np.empty_like(y)
        for i in range(1, 6):
            if i < 5:
                np.copyto(u, y)
                for j in range(i):
                    u += rodas.A[i, j] * k[j]
            else:
                u += k[4]
            model.set_time(self.t + rodas.CT[i] * h)
            model.rhs(u, self.fu)
            self.stats["nfev"] += 1
            rhs = self.fu
            for j in range(i):
                rhs += (rodas.C[i, j] / h) * k[j]
            if rodas.D[i] != 0.0:
                rhs += (h * rodas.D[i]) * f_t
            lin.solve(rhs, crow, k[i])
        self.stats["nsolve"] += 6
        model.set_time(self.t)
        y_new = u + k[5]
        if not np.all(np.isfinite(y_new)) or np.any(y_new[:n] <= 0.0):
            return None
        for r in range(2):
            self.kd[r] = rodas.H[r] @ k[:5]
        sc = _error_weights(model, y, y_new, self.rtol, self.atol)
        return y_new, error_norm(model, k[5], sc)

    def step(self):
        """Advance by one accepted step (not past t_bound)."""
        h = min(self.h, self.max_step)
        rejected = False
        while True:
            if self.t + h >= self.t_bound or self.t_bound - (self.t + h) < 1e-3 * h:
                h = self.t_bound - self.t
            if not h >= self.min_step * max(1.0, abs(self.t)):  # also catches NaN
                raise SolverError(
                    f"step size collapsed to {h:.3g} s at t = {self.t:.9g} s; last state at "
                    f"{_where(self.model, self.y)}. Try a smaller solver.rtol or another "
                    "solver.method."
                )
            res = self._attempt(h) if self.time_dependent else self._attempt_compiled(h)
            if res is None:
                self.stats["rejected"] += 1
                h *= 0.25
                rejected = True
                continue
            y_new, e = res
            if not math.isfinite(e):  # a non-finite error estimate is a rejected step
                self.stats["rejected"] += 1
                h *= 0.25
                rejected = True
                continue
            fac = 0.9 * e ** -0.25 if e > 0 else 6.0
            if e <= 1.0:
                break
            self.stats["rejected"] += 1
            h *= min(1.0, max(0.2, fac))
            rejected = True
        self.t_old, self.y_old = self.t, self.y
        self.t, self.y = self.t + h, y_new
        self.h = h * (min(1.0, fac) if rejected else min(6.0, max(0.2, fac)))
        self.stats["steps"] += 1
        self.last_step = h

    @property
    def next_step(self) -> float:
        """The step size the next ``step()`` starts from (with (t, y), RODAS4's whole state)."""
        return self.h

    def interpolate(self, t):
        """State at t within the last step (continuous extension of RODAS4)."""
        dt = self.t - self.t_old
        if dt == 0.0:
            return self.y.copy()
        th = (t - self.t_old) / dt
        th1 = 1.0 - th
        return th1 * self.y_old + th * (self.y + th1 * (self.kd[0] + th * self.kd[1]))

    def interpolate_mu_coefficients(self):
        """μ(θ) = c0 + c1 θ + c2 θ² + c3 θ³ on the last step, θ ∈ [0, 1]."""
        n = self.model.n
        m0, m1 = self.y_old[n], self.y[n]
        a, b = self.kd[0][n], self.kd[1][n]
        return m0, (m1 - m0) + a, b - a, -b


class ScipyIntegrator:
    """scipy.integrate BDF or Radau stepped directly, with the analytic sparse Jacobian."""

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, method="BDF",
                 first_step=None, max_step=np.inf, time_dependent=False):
        import scipy.integrate as si
        import scipy.sparse as sp

        self.model = model
        self.name = method.lower()
        n = model.n
        # pattern of the Jacobian: tridiagonal block, μ column, μ and slip rows
        self._rc = jacobian_pattern(n)
        self._f = np.empty(n + 2)
        atol_vec = model.atol_vector(atol)

        def fun(t, y):
            if time_dependent:
                model.set_time(t)
            return model.rhs(y).copy()

        def jac(t, y):
            if time_dependent:
                model.set_time(t)
            return sp.csc_matrix((model.jacobian_values(y, self._f), self._rc),
                                 shape=(n + 2, n + 2))

        cls = {"bdf": si.BDF, "radau": si.Radau}[self.name]
        self._s = cls(fun, t0, np.array(y0, dtype=float), t_bound, rtol=rtol, atol=atol_vec,
                      jac=jac, first_step=first_step, max_step=max_step, vectorized=False)
        self.t = self.t_old = float(t0)
        self.t_bound = float(t_bound)
        self.y = np.array(y0, dtype=float)
        self.y_old = self.y.copy()
        self._dense = None
        self.stats = {"steps": 0, "rejected": 0, "nfev": 0, "njev": 0, "nlu": 0, "nsolve": 0}

    def step(self):
        s = self._s
        t_prev, y_prev = s.t, s.y.copy()
        msg = s.step()
        if s.status == "failed":
            raise SolverError(f"scipy {self.name} failed at t = {s.t:.9g} s: {msg}; last state "
                              f"at {_where(self.model, y_prev)}")
        if not np.all(np.isfinite(s.y)) or np.any(s.y[: self.model.n] <= 0):
            raise SolverError(f"scipy {self.name} produced χ ≤ 0 or a non-finite state at "
                              f"t = {s.t:.9g} s: {_where(self.model, s.y)}")
        self.t_old, self.y_old = t_prev, y_prev
        self.t, self.y = s.t, s.y.copy()
        self._dense = s.dense_output()
        self.stats.update(steps=self.stats["steps"] + 1, nfev=s.nfev, njev=s.njev, nlu=s.nlu)
        self.last_step = self.t - self.t_old

    @property
    def next_step(self) -> float:
        return getattr(self, "last_step", math.nan)

    def interpolate(self, t):
        return self._dense(t) if self._dense is not None else self.y.copy()

    def interpolate_mu_coefficients(self):
        """Cubic in θ through the μ interpolant at θ = 0, 1/3, 2/3, 1."""
        n = self.model.n
        th = np.array([0.0, 1 / 3, 2 / 3, 1.0])
        mu = [self.interpolate(self.t_old + x * (self.t - self.t_old))[n] for x in th]
        return tuple(np.polynomial.polynomial.polyfit(th, mu, 3))


class CvodeIntegrator:
    """SUNDIALS CVODE (BDF, through scikit-sundae) stepped one internal step at a time.

    ``linsolver='gmres'`` (default) uses GMRES preconditioned by the exact O(N) bordered
    solve of I - γJ (``linalg.BorderedSystem`` with the analytic Jacobian), so each
    Krylov solve converges in about one iteration; ``'sparse'`` gives CVODE the analytic
    Jacobian in CSC form for SuperLU_MT; ``'dense'`` the dense analytic Jacobian.
    """

    def __init__(self, model, t0, y0, t_bound, rtol=1e-6, atol=1e-9, first_step=None,
                 max_step=np.inf, time_dependent=False, linsolver="gmres"):
        import sksundae as sun

        self.model, self.name = model, f"cvode-{linsolver}"
        n = model.n
        m = n + 2
        self.t_bound = float(t_bound)
        atol_vec = model.atol_vector(atol)
        f_buf = np.empty(m)
        lin = BorderedSystem(n)
        self.stats = {"steps": 0, "rejected": 0, "nfev": 0, "njev": 0, "nlu": 0, "nsolve": 0}
        stats = self.stats

        def rhsfn(t, y, yp):
            if time_dependent:
                model.set_time(t)
            model.rhs(np.asarray(y), f_buf)
            yp[:] = f_buf
            stats["nfev"] += 1

        opts = dict(method="BDF", rtol=rtol, atol=atol_vec, max_num_steps=10**9,
                    first_step=first_step or 0.0, max_step=0.0 if not np.isfinite(max_step)
                    else max_step)
        if linsolver == "gmres":
            def setup(t, y, yp, jok, jnew, gamma):
                y = np.asarray(y).copy()
                dl, dd, du, bcol, crow, dmu = model.jacobian(y, f_buf)
                lin.factor(y, dl, dd, du, bcol, crow, dmu, gamma, model.h / model.G_p)
                self._crow = crow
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
                vals = model.jacobian_values(np.asarray(y).copy(), f_buf)
                stats["njev"] += 1
                if linsolver == "sparse":
                    JJ[:] = vals[order]
                else:
                    JJ[:, :] = 0.0
                    JJ[rows, cols] = vals

            opts.update(linsolver=linsolver, jacfn=jacfn,
                        **({"sparsity": sparsity} if linsolver == "sparse" else {}))
        self._s = sun.cvode.CVODE(rhsfn, **opts)
        self._s.init_step(t0, np.array(y0, dtype=float))
        self.t = self.t_old = float(t0)
        self.y = np.array(y0, dtype=float)
        self.y_old = self.y.copy()

    def step(self):
        res = self._s.step(self.t_bound, method="onestep", tstop=self.t_bound)
        if not res.success:
            raise SolverError(f"CVODE failed at t = {self.t:.9g} s: {res.message}; last state at "
                              f"{_where(self.model, self.y)}")
        self.t_old, self.y_old = self.t, self.y
        self.t, self.y = float(np.ravel(res.t)[-1]), np.array(res.y).reshape(-1, self.y.size)[-1]
        if not np.all(np.isfinite(self.y)) or np.any(self.y[: self.model.n] <= 0):
            raise SolverError(f"CVODE produced χ ≤ 0 or a non-finite state at t = {self.t:.9g} s:"
                              f" {_where(self.model, self.y)}")
        self.stats["steps"] += 1
        self.last_step = self.t - self.t_old

    @property
    def next_step(self) -> float:
        return getattr(self, "last_step", math.nan)

    def interpolate(self, t):
        """Linear interpolation on the last step (CVODE's own interpolant is not exposed
        step by step without moving the solver)."""
        th = (t - self.t_old) / (self.t - self.t_old) if self.t > self.t_old else 1.0
        return (1 - th) * self.y_old + th * self.y

    def interpolate_mu_coefficients(self):
        n = self.model.n
        return self.y_old[n], self.y[n] - self.y_old[n], 0.0, 0.0


def make_integrator(method, model, t0, y0, t_bound, rtol, atol, max_step=np.inf,
                    first_step=None, time_dependent=False):
    """Integrator for ``solver.method`` (one of ``METHODS``)."""
    if method == "rodas4":
        return Rodas4(model, t0, y0, t_bound, rtol=rtol, atol=atol, max_step=max_step,
                      first_step=first_step, time_dependent=time_dependent)
    if method.startswith("cvode"):
        lin = method.split("-", 1)[1] if "-" in method else "gmres"
        return CvodeIntegrator(model, t0, y0, t_bound, rtol=rtol, atol=atol,
                               first_step=first_step, max_step=max_step,
                               time_dependent=time_dependent, linsolver=lin)
    return ScipyIntegrator(model, t0, y0, t_bound, rtol=rtol, atol=atol, method=method,
                           max_step=max_step, first_step=first_step,
                           time_dependent=time_dependent)


class Segmented:
    """Integrates across switching times without ever stepping over one.

    Between consecutive ``breaks`` a fresh integrator runs to exactly the break (the
    forcing is set for the new segment by ``start(t)``, which returns whether the forcing
    varies within it); the step size carries over. ``at_break`` is true right after a
    step that ended on a break, so a sample can be stored there.
    """

    def __init__(self, method, model, t0, y0, t_bound, rtol, atol, breaks=(), start=None,
                 first_step=None):
        self.method, self.model, self.rtol, self.atol = method, model, rtol, atol
        self.name = method
        self.t_bound = float(t_bound)
        self.ends = [b for b in sorted(breaks) if t0 < b < t_bound] + [self.t_bound]
        self.start = start or (lambda t: False)
        self.done = {k: 0 for k in ("steps", "rejected", "nfev", "njev", "nlu", "nsolve")}
        self.at_break = False
        first_step = first_step if first_step and math.isfinite(first_step) else None
        self.cur = self._segment(t0, np.asarray(y0, dtype=float), first_step)

    def _segment(self, t, y, first_step):
        end = self.ends.pop(0)
        td = self.start(t)
        first_step = min(first_step, end - t) if first_step else None
        return make_integrator(self.method, self.model, t, y, end, self.rtol, self.atol,
                               first_step=first_step, time_dependent=td)

    def step(self):
        cur = self.cur
        if cur.t >= cur.t_bound and cur.t < self.t_bound:
            for k in self.done:
                self.done[k] += cur.stats[k]
            h = getattr(cur, "last_step", None)
            self.cur = cur = self._segment(cur.t, cur.y, h)
        cur.step()
        self.at_break = cur.t >= cur.t_bound and cur.t < self.t_bound

    @property
    def next_step(self) -> float:
        """The first step size of the integrator that would continue from (t, y): with
        t, y and the segment (given by t), what a resumed run needs to continue exactly."""
        if self.at_break:
            return getattr(self.cur, "last_step", math.nan)
        return self.cur.next_step

    def __getattr__(self, name):  # t, y, t_old, y_old, interpolate, interpolate_mu_coefficients
        return getattr(self.cur, name)

    @property
    def stats(self):
        return {k: self.done[k] + self.cur.stats[k] for k in self.done}


def integrate(integ, callback=None, wall_limit=None):
    """Step ``integ`` to its t_bound, calling callback(integ) after every step."""
    t_start = time.perf_counter()
    while integ.t < integ.t_bound:
        integ.step()
        if callback is not None:
            callback(integ)
        if wall_limit and time.perf_counter() - t_start > wall_limit:
            break
    return integ
