"""Which states a run stores: ``Sampler``, called after every accepted step.

Samples are a regular grid in time (``output.dt``), every step where μ moved by
``output.dmu`` or log10 of the slip rate by ``output.dlog_rate`` since the last sample,
each extremum of μ inside a step (stress peaks and minima) and each minimum of μ̇ while
μ falls (the peaks of the slip rate: μ̇ = (G/p)(v/h - ⟨γ̇pl⟩), so the largest
⟨γ̇pl⟩ is the smallest μ̇), both located on the integrator's continuous extension (one
that falls on a step boundary, where μ̇ or μ̈ changes sign from one step's extension to the
next, is the boundary itself; a slip-rate peak only if the slip rate says so too), every
switching time of the forcing, and the final state. γ̇pl of a sample is evaluated at ρ(z, t) of the sample's own time.

With ``output.profile_dt`` = P > 0 only some samples keep their profiles χ(z), γ̇pl(z):
the first regular sample at or after each multiple of P, the initial state, the switching
times and the final state. The others keep their scalars (and the localization diagnostics
of their γ̇pl(z)); the writer stores their profile rows as NaN.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from . import _cache
from .errors import SolverError

_cache.begin()  # the rules below are compiled: ``stepper.advance`` applies them too


@nb.njit(cache=True)
def peak_at_start(c1, c2, c3, end_d1, end_d2):
    """What the boundary between the last step (μ'(1) = end_d1, ``trend_at_end`` =
    end_d2) and this one (the cubic c) is by the extensions: 1 a stress extremum (μ'
    changes sign), 2 a candidate slip-rate peak (μ' < 0 falls into it and rises after it,
    by μ'' and by the secant μ'(1/2) − μ'(0) alike), else 0."""
    if c1 * end_d1 < 0.0:
        return 1
    return 2 if c1 < 0.0 and end_d2 < 0.0 < c2 and c2 + 0.75 * c3 > 0.0 else 0


@nb.njit(cache=True)
def trend_at_end(c2, c3):
    """How μ' of the cubic ends: μ'(1) − μ'(1/2) where μ''(1) has its sign, else 0. The
    continuous extension is only continuous across steps, so μ'' at a step's end alone is
    not trusted: both must say μ' falls (or rises) into the boundary."""
    secant, curvature = c2 + 2.25 * c3, 2.0 * c2 + 6.0 * c3
    return secant if secant * curvature > 0.0 else 0.0


@nb.njit(cache=True)
def log10_rate(rate):
    return math.log10(max(abs(rate), 1e-300))


@nb.njit(cache=True)
def profile_at(k, ratio):
    """Whether the regular sample k keeps its profiles: the first at or after a multiple
    of output.profile_dt, ``ratio`` = output.dt / output.profile_dt (inf: every one)."""
    r = ratio * (1 + 1e-12)
    return math.isinf(r) or math.floor(k * r) > math.floor((k - 1) * r)


@nb.njit(cache=True)
def critical_points(a, b, c):
    """(count, first, second): the roots in (0, 1) of a + b θ + c θ² (the derivative of
    the μ cubic), ascending."""
    if c == 0.0:
        if b != 0.0 and 0.0 < -a / b < 1.0:
            return 1, -a / b, 0.0
        return 0, 0.0, 0.0
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return 0, 0.0, 0.0
    sq = math.sqrt(disc)
    q = -0.5 * (b + math.copysign(sq, b))  # roots q/c and a/q without cancellation
    r1 = q / c
    r2 = a / q if q != 0.0 else math.nan
    lo, hi = (r2, r1) if r2 < r1 else (r1, r2)
    nc = 0
    first = second = 0.0
    for r in (lo, hi):
        if 0.0 < r < 1.0:
            if nc == 0:
                first = r
            else:
                second = r
            nc += 1
    return nc, first, second


_cache.end()


class Sampler:
    """Feeds an ``OutputWriter``; ``state`` (and ``state=`` on construction) is what a
    checkpoint must carry for a resumed run to store exactly the same samples."""

    def __init__(self, writer, model, vibration, dt, mu_step, log_rate_step, state=None,
                 t0=0.0, profile_dt=0.0):
        self.w, self.model, self.vib = writer, model, vibration
        self.dt, self.mu_step, self.log_rate_step = dt, mu_step, log_rate_step
        self.ratio = dt / profile_dt if profile_dt > 0 else math.inf
        k, last_t, last_mu, last_lr, d1, d2 = state or (1, -math.inf, math.nan, math.nan,
                                                         math.nan, math.nan)
        self.k, self.last_t, self.last_mu, self.last_lr = int(k), last_t, last_mu, last_lr
        self.end_d1, self.end_d2 = d1, d2  # μ'(1) and trend_at_end of the last step's cubic
        if state is not None:  # the next regular time after t0 on this run's grid (a resume
            self.k = _next_regular(t0, dt)  # may change output.dt; unchanged: the same k)
        self.last_rate = 10.0**last_lr if math.isfinite(last_lr) else 0.0  # slip rate [m/s]

    @property
    def state(self) -> tuple:
        return (self.k, self.last_t, self.last_mu, self.last_lr, self.end_d1, self.end_d2)

    def plastic_rate(self, t, y):
        """γ̇pl(z) [1/s] of state y at time t (ρ right-continuous at a switch, as g(t))."""
        return self.model.plastic_rate(y, rho=self.vib.rho(t), t=t)

    def slip_rate(self, gpl, y):
        """h⟨γ̇pl⟩ [m/s] of the plastic-rate profile of state y."""
        return self.model.slip_rate(gpl, y)

    def _rate_peak(self, integ, t0, t1, guess):
        """The time of the largest slip rate near ``guess`` in (t0, t1): golden-section
        steps on h⟨γ̇pl⟩ of the interpolated state (the inflection of the μ cubic is only
        its first approximation on a sharp peak)."""
        def rate(t):
            y = integ.interpolate(t)
            return self.slip_rate(self.plastic_rate(t, y), y)

        w = 0.25 * (t1 - t0)
        a, b = max(t0, guess - w), min(t1, guess + w)
        g = 0.5 * (math.sqrt(5.0) - 1.0)
        c, d = b - g * (b - a), a + g * (b - a)
        fc, fd = rate(c), rate(d)
        for _ in range(12):
            if fc > fd:
                b, d, fd = d, c, fc
                c = b - g * (b - a)
                fc = rate(c)
            else:
                a, c, fc = c, d, fd
                d = a + g * (b - a)
                fd = rate(d)
        best = 0.5 * (a + b)
        return best if rate(best) >= rate(guess) else guess

    def _rate_peak_at(self, integ, t0, t1) -> bool:
        """A candidate slip-rate peak at the step's start t0 is one if h⟨γ̇pl⟩ there is at
        least that of the last sample and of the state a twentieth of the step later (μ̇ of
        the extension near a sharp peak is not accurate enough alone)."""
        rate = self.slip_rate(self.plastic_rate(t0, integ.y_old), integ.y_old)
        t = t0 + 0.05 * (t1 - t0)
        y = integ.interpolate(t)
        after = self.slip_rate(self.plastic_rate(t, y), y)
        return not log10_rate(rate) < self.last_lr and rate >= after  # (none yet: NaN)

    def store(self, t, y, gpl=None, profile=True):
        if t <= self.last_t:
            return
        gpl = self.plastic_rate(t, y) if gpl is None else gpl
        if not np.all(np.isfinite(gpl)):
            raise SolverError(f"the plastic rate is not finite at t = {t:.9g} s (a state the "
                              "model cannot evaluate); nothing from there on is stored")
        self.w.append(t, y, gpl, self.vib.g(t), self.model.pressure(t), profile)
        self.last_t = t
        self.last_rate = self.slip_rate(gpl, y)
        self.last_lr = log10_rate(self.last_rate)
        self.last_mu = self.model.layout.mu(y)

    def __call__(self, integ):
        t0, t1 = integ.t_old, integ.t
        every = math.isinf(self.ratio)
        times = []
        while self.k * self.dt <= t1 * (1 + 1e-12):
            tk = min(self.k * self.dt, t1)
            if tk > t0:
                times.append((tk, profile_at(self.k, self.ratio)))
            self.k += 1
        c0, c1, c2, c3 = integ.mu_cubic()
        kind = peak_at_start(c1, c2, c3, self.end_d1, self.end_d2)
        if kind == 1 or (kind == 2 and self._rate_peak_at(integ, t0, t1)):
            times.append((t0, every))
        self.end_d1, self.end_d2 = c1 + 2.0 * c2 + 3.0 * c3, trend_at_end(c2, c3)
        nc, *roots = critical_points(c1, 2.0 * c2, 3.0 * c3)
        for th in roots[:nc]:
            times.append((t0 + th * (t1 - t0), every))
        if c3 > 0.0:  # μ'' = 2 c2 + 6 c3 θ rises through 0: a minimum of μ'
            th = -c2 / (3.0 * c3)
            if 0.0 < th < 1.0 and c1 + 2.0 * c2 * th + 3.0 * c3 * th * th < 0.0:
                times.append((self._rate_peak(integ, t0, t1, t0 + th * (t1 - t0)), every))
        y = integ.y
        final = t1 >= integ.t_bound or getattr(integ, "at_break", False)
        for t, profile in sorted(times, key=lambda x: (x[0], not x[1])):  # a tie keeps profiles
            if t == t0:
                self.store(t, integ.y_old, profile=profile)
            elif t < t1:
                self.store(t, integ.interpolate(t), profile=profile)
            else:
                self.store(t, y, profile=profile or final)
        if final:
            self.store(t1, y)  # the final state and each switching time are stored
        if self.last_t >= t1:
            return
        # rodas4 has γ̇pl(t1) from its next Jacobian; at ρ = 0 it is this sampler's bit for
        # bit, with vibration it takes ρ from the segment, not right-continuous as stored
        now = integ.plastic_rate_now()
        same = None if self.model.vibrated else now
        if abs(self.model.layout.mu(y) - self.last_mu) >= self.mu_step:
            self.store(t1, y, same, every)
            return
        gpl = self.plastic_rate(t1, y) if now is None else now
        if abs(log10_rate(self.slip_rate(gpl, y)) - self.last_lr) >= self.log_rate_step:
            self.store(t1, y, gpl if now is None else same, every)


def _next_regular(t, dt):
    """The smallest k ≥ 1 with k dt > t (1 + 1e-12): the sampler's index after a step to t."""
    k = max(1, int(t * (1 + 1e-12) // dt))
    while k * dt <= t * (1 + 1e-12):
        k += 1
    while k > 1 and (k - 1) * dt > t * (1 + 1e-12):
        k -= 1
    return k
