"""Many RODAS4 steps and their sampling in one compiled call: ``advance``, driven by
``Stepper``.

At N = 1 the Python around a step (``Rodas4.step``, ``sampling.Sampler.__call__``, the
writer's buffer) cost about five times the step's own arithmetic. ``advance`` takes
accepted steps of the default integrator and makes the sampler's choices after each one
with the same arithmetic in the same order as ``Rodas4.step`` followed by
``Sampler.__call__`` (layer averages by numpy's pairwise sum, ``pairwise_sum``), so a run
stores bit for bit the same samples and checkpoints either way (tests/test_stepper.py).
The samples go into row buffers that ``Stepper`` hands to the writer in blocks.
``advance_times`` takes the same steps (``_step``) for ``runner.simulate``: the states at
given times and the extrema of μ, as its Python loop reads them.

``advance`` returns to Python after ``max_steps`` steps and before any step it does not
take: one that may end the forcing segment (the sample at a switch takes the next
segment's ρ and is final there), one whose samples might overflow the buffer, and a
collapsing step size (Python raises the error). Segments where g(t) is not constant stay
in Python entirely (a ρ ramp: g(t) of the schedule is not the segment's linear form to
the last bit; a schedule without vibration, whose g(t) has no breaks). No library runs a
caller's Rosenbrock method and event logic inside compiled code, so it is written here.
"""

from __future__ import annotations

import math
import time

import numba as nb
import numpy as np

from . import _cache
from .laws import plastic_rate
from .layer import C_G0, C_G1, C_P0, C_P1, C_PREF, pressure_at
from .integrators.base import STATS
from .integrators.rodas4 import Rodas4
from .rodas import attempt, controller_factor, count_attempt
from .sampling import critical_points, log10_rate, peak_at_start, profile_at, trend_at_end

_cache.begin()  # numba's on-disk cache for the kernels below (see _cache)

STEPS_DONE, PYTHON_STEP, FULL, COLLAPSED = range(4)
# sampler state s: k, last_t, last_mu, last_lr, end_d1, end_d2, last_rate (Sampler.state)
# sampler parameters sp: dt, mu_step, log_rate_step, ratio, vibrated, h, uniform
# integrator state ist: t, t_old, next step size, last step size, a collapsed step size;
# stats: base.STATS


@nb.njit(cache=True)
def _block_sum(a, lo, n):
    """numpy's pairwise sum of at most 128 numbers: eight accumulators."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@nb.njit(cache=True)
def pairwise_sum(a, n, ws, o):
    """Σ a[:n] exactly as numpy's add.reduce sums a contiguous float64 array: blocks of
    at most 128 (``_block_sum``) added pairwise, each half split at a multiple of 8.
    numpy recurses; this walks the same tree with a stack in ``ws[o:o+256]`` (numba's
    cache cannot load recursive functions reliably)."""
    if n <= 128:
        return 0.0 + _block_sum(a, 0, n)
    top, nv = 0, 0  # frames (lo, size, stage) at ws[o + 3i:]; partial sums at ws[o + 192:]
    ws[o], ws[o + 1], ws[o + 2] = 0.0, n, 0.0
    while top >= 0:
        lo, m = int(ws[o + 3 * top]), int(ws[o + 3 * top + 1])
        if m <= 128:
            ws[o + 192 + nv] = _block_sum(a, lo, m)
            nv += 1
            top -= 1
            continue
        m2 = m // 2
        m2 -= m2 % 8
        stage = ws[o + 3 * top + 2]
        if stage == 2.0:
            nv -= 1
            ws[o + 192 + nv - 1] = ws[o + 192 + nv - 1] + ws[o + 192 + nv]
            top -= 1
            continue
        ws[o + 3 * top + 2] = stage + 1.0  # 0: sum the left half first, 1: the right
        top += 1
        ws[o + 3 * top] = lo if stage == 0.0 else lo + m2
        ws[o + 3 * top + 1] = m2 if stage == 0.0 else m - m2
        ws[o + 3 * top + 2] = 0.0
    return 0.0 + ws[o + 192]


@nb.njit(cache=True)
def _slip_rate(gpl, sp, dz, tmp):
    """h⟨γ̇pl⟩ [m/s] as ``Sampler.slip_rate`` computes it (``layout.Layout.mean``); tmp:
    n + 256 floats of work space."""
    n = gpl.size
    if sp[6] != 0.0:
        return sp[5] * (pairwise_sum(gpl, n, tmp, n) / n)
    for i in range(n):
        tmp[i] = gpl[i] * dz[i]
    return sp[5] * (pairwise_sum(tmp, n, tmp, n) / sp[5])


@nb.njit(cache=True)
def _plastic_rate(t, y, P, C, prof, out):
    """γ̇pl(z) of state y at time t (``Sampler.plastic_rate`` where g is constant)."""
    pressure_at(t, P, C)
    n = out.size
    mu, g = y[n], C[C_G0]
    for i in range(n):
        out[i] = plastic_rate(mu, y[i], prof[i] * g, P)[0]


@nb.njit(cache=True)
def _interpolate(t, t_old, t_new, y_old, y, kd, out):
    """``Rodas4.interpolate``."""
    dt = t_new - t_old
    if dt == 0.0:
        for j in range(y.size):
            out[j] = y[j]
        return
    th = (t - t_old) / dt
    th1 = 1.0 - th
    for j in range(y.size):
        out[j] = th1 * y_old[j] + th * (y[j] + th1 * (kd[0, j] + th * kd[1, j]))


@nb.njit(cache=True)
def _rate_at(t, t_old, t_new, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp):
    _interpolate(t, t_old, t_new, y_old, y, kd, u)
    _plastic_rate(t, u, P, C, prof, g)
    return _slip_rate(g, sp, dz, tmp)


@nb.njit(cache=True)
def _rate_peak(t0, t1, guess, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp):
    """``Sampler._rate_peak``."""
    w = 0.25 * (t1 - t0)
    a, b = max(t0, guess - w), min(t1, guess + w)
    gr = 0.5 * (math.sqrt(5.0) - 1.0)
    c, d = b - gr * (b - a), a + gr * (b - a)
    fc = _rate_at(c, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp)
    fd = _rate_at(d, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp)
    for _ in range(12):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = _rate_at(c, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp)
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = _rate_at(d, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp)
    best = 0.5 * (a + b)
    if _rate_at(best, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp) >= \
            _rate_at(guess, t0, t1, y_old, y, kd, P, C, prof, sp, dz, u, g, tmp):
        return best
    return guess


@nb.njit(cache=True)
def _store(t, y, gpl, have, profile, s, sp, P, C, prof, dz, out_t, out_y, out_g, out_prof,
           out_rho, out_p, row, g, tmp):
    """``Sampler.store`` into row ``row`` of the buffers; the next free row."""
    if t <= s[1]:
        return row
    n = y.size - 2
    if not have:
        _plastic_rate(t, y, P, C, prof, g)
        gpl = g
    out_t[row] = t
    for j in range(y.size):
        out_y[row, j] = y[j]
    for j in range(n):
        out_g[row, j] = gpl[j]
    out_prof[row] = profile
    out_rho[row] = C[C_G0]
    out_p[row] = C[C_P0] + C[C_P1] * (t - C[C_PREF]) if C[C_P1] != 0.0 else C[C_P0]
    s[1] = t
    s[6] = _slip_rate(gpl, sp, dz, tmp)
    s[3] = log10_rate(s[6])
    s[2] = y[n]
    return row + 1


@nb.njit(cache=True)
def _step(ist, stats, y, y_old, y_new, rtol, atol, max_step, min_step, ctl, td, P, C, prof, X,
          geo, J, jac, fy, gy, LU, ipiv, scal, gpl, k, kd, f0, fu, ft, eager):
    """One accepted step of ``Rodas4.step`` that is not the last of its segment (the caller
    checks): y_old, y, kd, ist and stats updated; STEPS_DONE, or COLLAPSED (ist[4] the
    collapsed step size)."""
    n = y.size - 2
    fmin, fmax = ctl[2], ctl[3]
    t = ist[0]
    h = min(ist[2], max_step)
    rejected = False
    while True:
        if not h >= min_step * max(1.0, abs(t)):
            ist[4] = h  # (the next step size stays the controller's, as in Rodas4)
            return COLLAPSED
        fresh = jac[3] == 1.0
        e = attempt(t, y, h, P, C, prof, X, geo, rtol, atol, J, jac, fy, gy, LU, ipiv,
                    scal, gpl, k, kd, f0, fu, ft, y_new, t + h, eager)
        count_attempt(stats, (0 if fresh else 1) + (1 if 0.0 <= e <= 1.0 else 0), td)
        if e < 0.0 or not math.isfinite(e):
            stats[1] += 1
            h = 0.25 * h
            rejected = True
            continue
        if e <= 1.0:
            break
        stats[1] += 1
        h = h * min(1.0, max(fmin, controller_factor(e, ctl)))
        rejected = True
    for j in range(n + 2):
        y_old[j] = y[j]
        y[j] = y_new[j]
    fac = controller_factor(e, ctl)
    ist[0] = t + h
    ist[1] = t
    ist[3] = h
    ist[2] = h * (min(1.0, fac) if rejected else min(fmax, max(fmin, fac)))
    stats[0] += 1
    return STEPS_DONE


@nb.njit(cache=True, nogil=True)  # the writer thread writes meanwhile (output._stream)
def advance(ist, stats, y, y_old, y_new, t_bound, rtol, atol, max_step, min_step, ctl, td,
            P, C, prof, X, geo, J, jac, fy, gy, LU, ipiv, scal, gpl, k, kd, f0, fu, ft,
            s, sp, dz, out_t, out_y, out_g, out_prof, out_rho, out_p, wt, wf, u, g, tmp,
            sample, max_steps):
    """Up to ``max_steps`` steps of ``Rodas4.step`` (eager Jacobians: never the last of
    the segment ending at ``t_bound``), each followed by ``Sampler.__call__``. ``ctl`` =
    (safety, exponent, fmin, fmax) of the step-size controller. Returns (code, rows
    stored): STEPS_DONE, PYTHON_STEP (the next step is left to Python), FULL (its
    samples might not fit the buffer) or COLLAPSED (ist[4] the collapsed step size).
    ``sample`` False takes the steps alone (``benchmarks/output_cost.py``)."""
    n = y.size - 2
    row = 0
    dt_s, mu_step, lr_step, ratio = sp[0], sp[1], sp[2], sp[3]
    vibrated = sp[4] != 0.0
    every = math.isinf(ratio)
    cap = out_t.size
    eager = cap >= 0  # True, but typed bool: a literal would compile attempt a second time
    for _ in range(max_steps):
        t = ist[0]
        h = min(ist[2], max_step)
        if t + h >= t_bound or t_bound - (t + h) < 1e-3 * h:
            return PYTHON_STEP, row
        if sample and row + ((t + h) * (1 + 1e-12) / dt_s - s[0] + 2.0) + 6.0 > cap:
            return FULL, row
        if _step(ist, stats, y, y_old, y_new, rtol, atol, max_step, min_step, ctl, td, P, C,
                 prof, X, geo, J, jac, fy, gy, LU, ipiv, scal, gpl, k, kd, f0, fu, ft,
                 eager) == COLLAPSED:
            return COLLAPSED, row
        t0, t1 = ist[1], ist[0]
        if not sample:
            continue

        nt = 0  # the sampler's candidate times (wt) and whether they keep profiles (wf)
        while s[0] * dt_s <= t1 * (1 + 1e-12):
            tk = min(s[0] * dt_s, t1)
            if tk > t0:
                wt[nt] = tk
                wf[nt] = profile_at(s[0], ratio)
                nt += 1
            s[0] += 1
        c1, c2, c3 = (y[n] - y_old[n]) + kd[0, n], kd[1, n] - kd[0, n], -kd[1, n]
        kind = peak_at_start(c1, c2, c3, s[4], s[5])
        if kind == 2:
            _plastic_rate(t0, y_old, P, C, prof, g)
            r0 = _slip_rate(g, sp, dz, tmp)
            after = _rate_at(t0 + 0.05 * (t1 - t0), t0, t1, y_old, y, kd, P, C, prof, sp, dz,
                             u, g, tmp)
            kind = 1 if not log10_rate(r0) < s[3] and r0 >= after else 0
        if kind == 1:
            wt[nt] = t0
            wf[nt] = every
            nt += 1
        s[4] = c1 + 2.0 * c2 + 3.0 * c3
        s[5] = trend_at_end(c2, c3)
        nc, r_a, r_b = critical_points(c1, 2.0 * c2, 3.0 * c3)
        for i in range(nc):
            wt[nt] = t0 + (r_a if i == 0 else r_b) * (t1 - t0)
            wf[nt] = every
            nt += 1
        if c3 > 0.0:
            th = -c2 / (3.0 * c3)
            if 0.0 < th < 1.0 and c1 + 2.0 * c2 * th + 3.0 * c3 * th * th < 0.0:
                wt[nt] = _rate_peak(t0, t1, t0 + th * (t1 - t0), y_old, y, kd, P, C, prof,
                                    sp, dz, u, g, tmp)
                wf[nt] = every
                nt += 1
        for i in range(1, nt):  # stable insertion sort by (t, not profile)
            ti, fi = wt[i], wf[i]
            j = i - 1
            while j >= 0 and (wt[j] > ti or (wt[j] == ti and not wf[j] and fi)):
                wt[j + 1], wf[j + 1] = wt[j], wf[j]
                j -= 1
            wt[j + 1], wf[j + 1] = ti, fi
        for i in range(nt):
            ti = wt[i]
            if ti == t0:
                row = _store(ti, y_old, g, False, wf[i], s, sp, P, C, prof, dz, out_t, out_y,
                             out_g, out_prof, out_rho, out_p, row, g, tmp)
            elif ti < t1:
                _interpolate(ti, t0, t1, y_old, y, kd, u)
                row = _store(ti, u, g, False, wf[i], s, sp, P, C, prof, dz, out_t, out_y,
                             out_g, out_prof, out_rho, out_p, row, g, tmp)
            else:
                row = _store(ti, y, g, False, wf[i], s, sp, P, C, prof, dz, out_t, out_y,
                             out_g, out_prof, out_rho, out_p, row, g, tmp)
        if s[1] >= t1:
            continue
        if abs(y[n] - s[2]) >= mu_step:
            row = _store(t1, y, gy, not vibrated, every, s, sp, P, C, prof, dz, out_t, out_y,
                         out_g, out_prof, out_rho, out_p, row, g, tmp)
            continue
        if abs(log10_rate(_slip_rate(gy, sp, dz, tmp)) - s[3]) >= lr_step:
            row = _store(t1, y, gy, not vibrated, every, s, sp, P, C, prof, dz, out_t, out_y,
                         out_g, out_prof, out_rho, out_p, row, g, tmp)
    return STEPS_DONE, row


@nb.njit(cache=True)
def advance_times(ist, stats, y, y_old, y_new, t_bound, rtol, atol, max_step, min_step, ctl,
                  td, P, C, prof, X, geo, J, jac, fy, gy, LU, ipiv, scal, gpl, k, kd, f0, fu,
                  ft, times, pos, ys, ps, ext, rates, rate, sp, dz, g, tmp, max_steps):
    """Up to ``max_steps`` steps as in ``advance``, until times[-1] is reached, each
    followed by what ``runner.simulate`` does after a step: at every time of ``times``
    inside the step, the state into ys[pos[0]], ... (the continuous extension, the
    step's end state at its end), p(t) into ps and, with ``rates`` (where g is constant),
    h⟨γ̇pl⟩ into ``rate``; with ``ext`` of two columns, every critical point of μ's cubic
    inside the step (time, μ) into ext[pos[1]], .... Returns STEPS_DONE, PYTHON_STEP,
    FULL (ext might overflow) or COLLAPSED."""
    n = y.size - 2
    eager = ext.size >= 0
    for _ in range(max_steps):
        if pos[0] >= times.size:
            return STEPS_DONE
        t = ist[0]
        h = min(ist[2], max_step)
        if t + h >= t_bound or t_bound - (t + h) < 1e-3 * h:
            return PYTHON_STEP
        if pos[1] + 2 > ext.shape[0]:
            return FULL
        if _step(ist, stats, y, y_old, y_new, rtol, atol, max_step, min_step, ctl, td, P, C,
                 prof, X, geo, J, jac, fy, gy, LU, ipiv, scal, gpl, k, kd, f0, fu, ft,
                 eager) == COLLAPSED:
            return COLLAPSED
        t0, t1 = ist[1], ist[0]
        if ext.shape[1] == 2:  # Rodas4.mu_cubic, then runner.simulate's extrema
            m0, a, b = y_old[n], kd[0, n], kd[1, n]
            c1, c2, c3 = (y[n] - m0) + a, b - a, -b
            nc, r_a, r_b = critical_points(c1, 2.0 * c2, 3.0 * c3)
            for i in range(nc):
                th = r_a if i == 0 else r_b
                ext[pos[1], 0] = t0 + th * (t1 - t0)
                ext[pos[1], 1] = m0 + th * (c1 + th * (c2 + th * c3))
                pos[1] += 1
        read_times(t0, t1, y_old, y, kd, times, pos, ys, ps, rates, rate, sp, dz, g, tmp, P, C,
                   prof, False)
    return STEPS_DONE


@nb.njit(cache=True)
def read_times(t0, t1, y_old, y, kd, times, pos, ys, ps, rates, rate, sp, dz, g, tmp, P, C,
               prof, inside):
    """``runner.simulate``'s reads in the step (t0, t1] (``inside``: in (t0, t1) only) from
    times[pos[0]] on: the state (continuous extension, the end state at t1), p and, with
    ``rates``, h⟨γ̇pl⟩ at the segment's constant g."""
    n = y.size - 2
    while pos[0] < times.size and (times[pos[0]] < t1 or (times[pos[0]] == t1 and not inside)):
        i, ti = pos[0], times[pos[0]]
        if ti < t1:
            _interpolate(ti, t0, t1, y_old, y, kd, ys[i])
        else:
            for j in range(n + 2):
                ys[i, j] = y[j]
        ps[i] = C[C_P0] + C[C_P1] * (ti - C[C_PREF]) if C[C_P1] != 0.0 else C[C_P0]
        if rates:
            _plastic_rate(ti, ys[i], P, C, prof, g)
            rate[i] = _slip_rate(g, sp, dz, tmp)
        pos[0] += 1


_cache.end()


class Stepper:
    """Runs a run's steps through ``advance`` where it can (``usable``): ``chunk()`` takes
    them, then brings the integrator and the sampler up to date and hands the samples
    to the writer, so Python code after a chunk sees what it would after a step. Without
    a sampler it takes the steps alone (``integrate``)."""

    def __init__(self, integ, model, sampler=None, writer=None, rows=512):
        self.integ, self.model, self.sampler, self.writer = integ, model, sampler, writer
        n, m = model.n, model.n + 2
        lay = model.layout
        smp = sampler
        self.sp = np.array([smp.dt if smp else 1.0, smp.mu_step if smp else 0.0,
                            smp.log_rate_step if smp else 0.0, smp.ratio if smp else 0.0,
                            float(model.vibrated), model.h, float(lay.uniform)])
        self.dz = np.ascontiguousarray(lay.dz, dtype=float)
        self._buffers(rows if smp else 1)
        self.max_rows = max(rows, int(32e6 // (8 * (2 * n + 12))))  # as the writer's buffer
        self.y, self.y_old, self.y_new = np.empty(m), np.empty(m), np.empty(m)
        self.ist, self.stats, self.s = np.empty(5), np.zeros(6, dtype=np.int64), np.zeros(7)
        self.max_steps = 1  # the first chunk one step: a stop request is seen at once

    def _buffers(self, rows):
        n, m = self.model.n, self.model.n + 2
        self.out = (np.empty(rows), np.empty((rows, m)), np.empty((rows, n)),
                    np.empty(rows, dtype=np.bool_), np.empty(rows), np.empty(rows))
        self.work = (np.empty(rows + 8), np.empty(rows + 8, dtype=np.bool_), np.empty(m),
                     np.empty(n), np.empty(n + 256))

    @property
    def cur(self):
        """The integrator of the current forcing segment."""
        return getattr(self.integ, "cur", self.integ)

    def usable(self) -> bool:
        """Whether the next step is one for ``advance``: a rodas4 step that does not start
        at the end of its segment, in a segment where the sampler's g(t) is constant."""
        if not self.rodas4() or not self.cur.t < self.cur.t_bound:
            return False
        return self.sampler is None or self.g_constant(self.sampler.vib)

    def rodas4(self) -> bool:
        """Whether the current segment's integrator is ``Rodas4`` (the compiled one)."""
        return type(self.cur) is Rodas4

    def g_constant(self, vib) -> bool:
        """Whether g(t) of ``vib`` is the current segment's constant C[C_G0] to the bit."""
        return self.model.C[C_G1] == 0.0 and (vib.schedule == "always" or vib.rho_w != 0.0)

    def _call(self, kernel, tail, budget):
        """``kernel`` (``advance`` or ``advance_times``) on the integrator's state with the
        trailing arguments ``tail``, then the integrator brought up to date; returns
        (kernel's result, steps taken)."""
        integ, m, cur = self.integ, self.model, self.cur
        ist, stats = self.ist, self.stats
        ist[:] = cur.t, cur.t_old, cur.h, cur.last_step, math.nan
        stats[:] = 0
        self.y[:] = cur.y
        self.y_old[:] = cur.y_old
        ctl = cur.control
        ctl_v = np.array([ctl.safety, ctl.exponent, ctl.fmin, ctl.fmax])
        t_wall = time.perf_counter()
        res = kernel(ist, stats, self.y, self.y_old, self.y_new, cur.t_bound, cur.rtol,
                     cur.atol, cur.max_step, cur.min_step, ctl_v, m.time_dependent, *m.args,
                     m.J, cur.jac, cur.fy, cur.gy, cur.lin.LU, cur.lin.ipiv, cur.lin.scal,
                     m.gpl, cur.k, cur.kd, cur.f0, cur.fu, cur.ft, *tail, self.max_steps)
        steps = int(stats[0])
        for key, v in zip(STATS, stats):
            cur.stats[key] += int(v)
        cur.h = ist[2]
        if steps:
            cur.t, cur.t_old, cur.last_step = ist[0], ist[1], ist[3]
            cur.y, cur.y_old = self.y.copy(), self.y_old.copy()
            integ.at_break = False
            per = (time.perf_counter() - t_wall) / steps
            self.max_steps = max(1, min(100_000, int(budget / per)))
        return res, steps

    def chunk(self, budget=0.02) -> int:
        """Steps taken (0: the next one is Python's, ``integ.step()``); about ``budget``
        seconds of them."""
        smp, s = self.sampler, self.s
        if smp:
            s[:] = (smp.k, smp.last_t, smp.last_mu, smp.last_lr, smp.end_d1, smp.end_d2,
                    smp.last_rate)
        (code, rows), steps = self._call(
            advance, (s, self.sp, self.dz, *self.out, *self.work, smp is not None), budget)
        if smp:
            smp.k, smp.last_t, smp.last_mu, smp.last_lr = int(s[0]), s[1], s[2], s[3]
            smp.end_d1, smp.end_d2, smp.last_rate = s[4], s[5], s[6]
        if rows:
            t, Y, G, prof, g, p = (a[:rows] for a in self.out)
            self.writer.append_rows(t, Y, G, g, p, prof)
        if code == COLLAPSED:
            self.cur.collapsed(self.ist[4])
        if code == FULL and rows == 0:  # this step is Python's; the next ones fit
            if len(self.out[0]) < self.max_rows:
                self._buffers(min(4 * len(self.out[0]), self.max_rows))
            return 0
        return steps

    def read_step(self, times, pos, ys, ps, rates, rate):
        """After a Python step of rodas4: ``read_times`` inside it (a time at its end stays
        Python's: there ρ is the next segment's)."""
        cur, m = self.cur, self.model
        read_times(cur.t_old, cur.t, cur.y_old, cur.y, cur.kd, times, pos, ys, ps, rates, rate,
                   self.sp, self.dz, *self.work[3:], m.P, m.C, m.prof, True)

    def chunk_times(self, times, pos, ys, ps, ext, rates, rate, budget=0.02):
        """``runner.simulate``'s steps (``advance_times``): states and p at ``times`` into
        ys and ps (slip rates into ``rate`` if ``rates``) and μ's critical points into ext,
        from pos = [next time, next extremum]; returns (steps taken, ext), ext grown when
        full (0 steps: the next one is Python's)."""
        tail = (times, pos, ys, ps, ext, rates, rate, self.sp, self.dz, *self.work[3:])
        code, steps = self._call(advance_times, tail, budget)
        if code == COLLAPSED:
            self.cur.collapsed(self.ist[4])
        if code == FULL and steps == 0:
            return self.chunk_times(times, pos, ys, ps, grow(ext), rates, rate, budget)
        return steps, ext


def grow(ext):
    """A copy of the extrema buffer ``ext`` with more than twice its rows."""
    out = np.empty((2 * ext.shape[0] + 8, ext.shape[1]))
    out[:ext.shape[0]] = ext
    return out


def integrate(integ, model, wall_limit=None, until=None, fast=None, chunk=None, on_step=None):
    """``integrators.base.integrate`` with compiled chunks: steps to ``until`` (default
    t_bound), by ``chunk()`` where ``fast.usable()`` (default: ``Stepper(integ, model).chunk``,
    the steps alone: what a run's integration costs), else ``integ.step()`` followed by
    ``on_step(integ)``; TimeoutError beyond ``wall_limit`` [s]."""
    fast = Stepper(integ, model) if fast is None else fast
    chunk = fast.chunk if chunk is None else chunk
    end = integ.t_bound if until is None else until
    t_start = time.perf_counter()
    while integ.t < end:
        if not (fast.usable() and chunk()):
            integ.step()
            if on_step is not None:
                on_step(integ)
        if wall_limit and time.perf_counter() - t_start > wall_limit:
            raise TimeoutError(f"exceeded the {wall_limit:.3g} s budget at t = {integ.t:.3g} s")
    return integ
