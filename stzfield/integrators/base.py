"""The contract every integrator keeps, and the one integration loop.

An integrator advances y = [χ_0..χ_{N-1}, μ, s] of a ``layer.LayerModel`` from t0 to
t_bound. Callers (the run driver, the sampler, ``bench``, the tests) use exactly the
members of ``Integrator`` below, nothing else.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod

import numpy as np

from ..errors import SolverError

STATS = ("steps", "rejected", "nfev", "njev", "nlu", "nsolve")


def new_stats() -> dict:
    """The solver counters every integrator keeps (all integers)."""
    return dict.fromkeys(STATS, 0)


def where(model, y) -> str:
    """The worst cell of a state, for error messages."""
    lay = model.layout
    chi = lay.chi(y)
    bad = ~np.isfinite(chi) | (chi <= 0)
    i = int(np.argmax(bad)) if bad.any() else int(np.argmin(chi))
    return f"cell {i} (z = {lay.z[i]:.4g} m), χ = {chi[i]:.4g}, μ = {lay.mu(y):.4g}"


class Integrator(ABC):
    """What callers use.

    Attributes: ``name``; ``t``, ``y`` (after the last step), ``t_old``, ``y_old``
    (before it), ``t_bound``, ``stats`` (``STATS`` counters), ``last_step`` (its size),
    ``next_step`` (the size the next step starts from), ``exact_resume`` (True when
    (t, y, next_step) is the integrator's whole state, so a run restarted from them
    continues bit for bit). Methods: ``step()`` (one accepted step, never past t_bound;
    SolverError if it cannot continue), ``interpolate(t)`` (the state within the last
    step), ``mu_cubic()`` (μ on the last step as a cubic in θ ∈ [0, 1], for locating
    stress peaks), ``plastic_rate_now()`` (γ̇pl(z) at (t, y) if the method has it already,
    else None).
    """

    name = ""
    exact_resume = False

    def __init__(self, model, t0, y0, t_bound, rtol, atol, first_step=None):
        self.model = model
        self.t = self.t_old = float(t0)
        self.y = np.array(y0, dtype=float)
        self.y_old = self.y.copy()
        self.t_bound = float(t_bound)
        self.rtol, self.atol = float(rtol), float(atol)
        self.stats = new_stats()
        self.last_step = math.nan

    @abstractmethod
    def step(self):
        """Advance by one accepted step (not past t_bound)."""

    @abstractmethod
    def interpolate(self, t) -> np.ndarray:
        """The state at t_old <= t <= t."""

    @property
    def next_step(self) -> float:
        return self.last_step

    def plastic_rate_now(self):
        """γ̇pl(z) [1/s] at (t, y) if the method evaluated it there already, else None."""
        return None

    def mu_cubic(self) -> tuple:
        """μ(θ) = c0 + c1 θ + c2 θ² + c3 θ³ on the last step: the cubic through the
        interpolant at θ = 0, 1/3, 2/3, 1 (integrators with an exact one override it)."""
        mu_of = self.model.layout.mu
        th = np.array([0.0, 1 / 3, 2 / 3, 1.0])
        mu = [mu_of(self.interpolate(self.t_old + x * (self.t - self.t_old))) for x in th]
        return tuple(np.polynomial.polynomial.polyfit(th, mu, 3))

    def check(self, y, when):
        """SolverError unless y is finite with χ > 0."""
        if not np.all(np.isfinite(y)) or np.any(self.model.layout.chi(y) <= 0):
            raise SolverError(f"{self.name} produced χ ≤ 0 or a non-finite state at "
                              f"t = {when:.9g} s: {where(self.model, y)}")


def integrate(integ, on_step=None, until=None, wall_limit=None):
    """The integration loop: step ``integ`` to ``until`` (default its t_bound), calling
    on_step(integ) after every accepted step; TimeoutError beyond ``wall_limit`` [s]."""
    end = integ.t_bound if until is None else until
    t_start = time.perf_counter()
    while integ.t < end:
        integ.step()
        if on_step is not None:
            on_step(integ)
        if wall_limit and time.perf_counter() - t_start > wall_limit:
            raise TimeoutError(f"exceeded the {wall_limit:.3g} s budget at t = {integ.t:.3g} s")
    return integ


class StepSizeController:
    """Step size for a method with an embedded error estimate of order ``order`` - 1
    (Hairer & Wanner, Solving ODEs II, §IV.8): with the error norm e (accept if e <= 1),
    the factor is safety · e^{-1/order}, clipped to [fmin, fmax], never growing right
    after a rejection; a failed attempt (singular matrix, non-finite or χ ≤ 0 state,
    non-finite e) divides the step by 4."""

    def __init__(self, order=4, safety=0.9, fmin=0.2, fmax=6.0):
        self.exponent = -1.0 / order
        self.safety, self.fmin, self.fmax = safety, fmin, fmax

    def factor(self, e):
        return self.safety * e ** self.exponent if e > 0 else self.fmax

    def after_failure(self, h):
        return 0.25 * h

    def after_rejection(self, h, e):
        return h * min(1.0, max(self.fmin, self.factor(e)))

    def after_accept(self, h, e, rejected):
        fac = self.factor(e)
        return h * (min(1.0, fac) if rejected else min(self.fmax, max(self.fmin, fac)))
