"""Integration across switching times of the forcing: ``Segmented``."""

from __future__ import annotations

import math

import numpy as np

from . import make
from .base import new_stats


class Segmented:
    """Integrates across switching times without ever stepping over one.

    Between consecutive ``breaks`` a fresh integrator runs to exactly the break (the
    forcing is set for the new segment by ``start(t, y)``, which returns the state the
    segment starts from: y, or y after a jump such as μ at a normal-stress step); the step
    size carries over.
    ``at_break`` is true right after a step that ended on a break, so a sample can be
    stored there. ``build(model, t0, y0, t_bound, rtol, atol, first_step=)`` makes each
    segment's integrator (default: ``make(method, ...)``; the moving mesh's otherwise).
    """

    def __init__(self, method, model, t0, y0, t_bound, rtol, atol, breaks=(), start=None,
                 first_step=None, build=None):
        self.method, self.model, self.rtol, self.atol = method, model, rtol, atol
        self.build = build or (lambda *a, **k: make(method, *a, **k))
        self.name = method
        self.t_bound = float(t_bound)
        self.ends = [b for b in sorted(breaks) if t0 < b < t_bound] + [self.t_bound]
        self.start = start or (lambda t, y: y)
        self.done = new_stats()
        self.at_break = False
        self.cur = self._segment(t0, np.asarray(y0, dtype=float), first_step)

    def _segment(self, t, y, first_step):
        end = self.ends.pop(0)
        y = self.start(t, y)
        first_step = min(first_step, end - t) if first_step and math.isfinite(first_step) else None
        return self.build(self.model, t, y, end, self.rtol, self.atol, first_step=first_step)

    def step(self):
        cur = self.cur
        if cur.t >= cur.t_bound and cur.t < self.t_bound:
            for k in self.done:
                self.done[k] += cur.stats[k]
            h = cur.last_step
            self.cur = cur = self._segment(cur.t, cur.y, h)
        cur.step()
        self.at_break = cur.t >= cur.t_bound and cur.t < self.t_bound

    @property
    def next_step(self) -> float:
        """The first step size of the integrator that would continue from (t, y): with
        t, y and the segment (given by t), what a resumed run needs to continue exactly."""
        if self.at_break:
            return self.cur.last_step
        return self.cur.next_step

    @property
    def exact_resume(self) -> bool:
        return self.cur.exact_resume

    def __getattr__(self, name):  # the segment's t, y, t_old, y_old, t_bound and methods
        return getattr(self.cur, name)

    @property
    def stats(self):
        return {k: self.done[k] + self.cur.stats[k] for k in self.done}
