"""Fit scene keys to a measured record, with uncertainties: ``fit(scene, record, free)``.

Misfit. With the free keys θ (any float scene key with a physical range), each run of
the scene (``runner.simulate``, read at the record's own times from the integrator's
continuous extension, at the fit's tolerance ``rtol``) gives the residuals

    r = [ w_mu (μ(t_i; θ) - μ_i) / σ_i ]                          term ``mu``
      ⊕ [ w_v (log10 v(t_i; θ) - log10 v_i) / σ_v ]              term ``slip_rate``
      ⊕ [ w_e (t_k(θ) - t_k)/σ_t, w_e (μ_k(θ) - μ_k)/σ, w_e (Δμ_k(θ) - Δμ_k)/σ ]  ``events``

(v floored at 1e-6 of the record's largest slip rate, below which a measurement is
noise; events k: the record's stress peaks with drops above 8 noise σ (the record's
``sigma_mu``, else estimated from its second differences), their μ and stress drops, ``diagnostics.stress_events``;
σ_i the record's ``sigma_mu``, else 1; σ_v in decades; σ_t the record's median sample
interval), and ``scipy.optimize.least_squares`` (trust-region reflective, bounds) minimises
½Σr². Keys bounded away from 0 are fitted as ln θ (scale-free steps); others as θ.

Jacobian: central differences, step 1e-6 in the fitted coordinate (one-sided at a bound
or where a run fails), the 2n runs of one Jacobian sent together to a Dask cluster of
worker processes (``workers``) or run in this process. Several starts: the scene's values
and ``starts - 1`` Sobol points within a factor ``spread`` of them; a start whose run
fails is dropped. Every run is cached by its parameters (and saved in the output folder as
it goes), so an interrupted fit run again replays what it had and goes on.

Uncertainties: at the optimum, the covariance s²(JᵀJ)⁻¹ (s² = 1 where the record gives the σ
of every term of the misfit, ``sigma_given``; else the residual variance 2 cost/(m - n), as
always with the slip-rate term, whose σ_v is assumed) through the SVD of J; a direction with no curvature is
reported, not inverted. Profiles: the misfit along each parameter over ±3σ (at most a
factor 4), re-minimised over the others at every point, so a flat valley shows as one.
A parameter is reported as constrained only if its 1σ is within a factor 2 (or a quarter
of its bounds), its profile rises by Δχ² ≥ 1 on both sides and finds no lower misfit, and,
where the record gives σ, χ²/(m - n) is not beyond 4 standard deviations above 1 (else the
model does not fit the record and its σ mean nothing). Far below 1 the report says that
the record scatters less than its σ (its 1σ ranges are then too wide, as for a noise-free
record with a stated σ, the way to ask what a planned measurement would constrain).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import RecordError, SceneError, SolverError, StzfieldError
from .files import replace_file
from .records import Record
from .scene import SCHEMA, Scene

TERMS = ("mu", "slip_rate", "events")
MODEL_SECTIONS = ("material", "initial", "loading", "effects")
NOT_MODEL = ("loading.duration",)
FD_STEP = 1e-6
PENALTY = 1e4  # residual of a run that failed (per component)
EVENT_GRID = 1000  # times per run where the record is an event table
EVENT_NOISE = 8.0  # a stress drop counts as an event above this many noise σ
RATE_FLOOR = 1e-6  # slip rates below this fraction of the record's largest count as equal
SIGMA_LOG_RATE = 0.1  # σ_v [decades] of the slip-rate term: an assumption, not the record's


@dataclass
class Problem:
    """What is fitted: the scene (at the fit's tolerance), the record, the free keys with
    their bounds and coordinates, the misfit terms and their weights."""

    scene: Scene
    record: Record
    free: tuple
    lo: np.ndarray
    hi: np.ndarray
    log: np.ndarray
    terms: dict
    sigma_log_rate: float = SIGMA_LOG_RATE
    events: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.free)

    @property
    def x_lo(self):
        return self.to_x(self.lo)

    @property
    def x_hi(self):
        return self.to_x(self.hi)

    def to_x(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        return np.where(self.log, np.log(np.where(self.log, v, 1.0)), v)

    def values(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.where(self.log, np.exp(x), x)

    def overrides(self, x) -> list:
        return [(k, float(v)) for k, v in zip(self.free, self.values(x))]

    @property
    def start(self) -> np.ndarray:
        return self.to_x([self.scene[k] for k in self.free])

    @property
    def times(self) -> np.ndarray:
        """Where each run is read: the record's times, or for an event table a uniform grid
        of ``EVENT_GRID`` times over the run."""
        if self.record.events is None:
            return self.record.t
        T = self.scene["loading.duration"]
        return np.linspace(0.0, T, EVENT_GRID + 1)

    def residuals(self, sim) -> np.ndarray:
        """r(θ) of a run (module docstring)."""
        rec, out = self.record, []
        sig = rec.sigma_mu if rec.sigma_mu is not None else 1.0
        if "mu" in self.terms:
            out.append(self.terms["mu"] * (sim["mu"] - rec.mu) / sig)
        if "slip_rate" in self.terms:
            floor = RATE_FLOOR * np.abs(rec.slip_rate).max()
            v = np.log10(np.maximum(np.abs(sim["slip_rate"]), floor))
            v_rec = np.log10(np.maximum(np.abs(rec.slip_rate), floor))
            out.append(self.terms["slip_rate"] * (v - v_rec) / self.sigma_log_rate)
        if "events" in self.terms:
            t, mu = self.times, sim["mu"]
            if self.record.events is not None:  # an event table: the exact extrema too
                ext = sim["extrema"]
                t = np.r_[t, ext[0]]
                order = np.argsort(t, kind="stable")
                t, mu = t[order], np.r_[mu, ext[1]][order]
            out.append(self.terms["events"] * self._event_residuals(t, mu))
        return np.concatenate(out)

    def _event_residuals(self, t, mu):
        from .diagnostics import stress_events

        ev = self.events
        peaks, mins = stress_events(t, mu, min_drop_abs=ev["min_drop_abs"])
        k = ev["t"].size
        m = min(k, peaks.size)
        sig = np.broadcast_to(ev["sigma"], (k,))
        sig_t = np.broadcast_to(ev["sigma_t"], (k,))
        # an event the run does not have counts as at the end of the run, with no drop: an
        # event that moves out of the run's end leaves it without a jump in its time
        tp, mp, mm = np.full(k, t[-1]), np.full(k, mu[-1]), np.full(k, mu[-1])
        tp[:m], mp[:m], mm[:m] = t[peaks[:m]], mu[peaks[:m]], mu[mins[:m]]
        r = np.empty(3 * k)
        r[0::3] = (tp - ev["t"]) / sig_t
        r[1::3] = (mp - ev["mu"]) / sig
        r[2::3] = (mp - mm - ev["drop"]) / sig
        return r

    def weight_vector(self) -> np.ndarray:
        """The weight of each residual (its term's)."""
        n = self.record.t.size if self.record.t is not None else 0
        size = {"mu": n, "slip_rate": n, "events": 3 * self.events.get("t", np.empty(0)).size}
        return np.concatenate([np.full(size[k], w) for k, w in self.terms.items()])

    @property
    def m(self) -> int:
        return self.weight_vector().size


def make_problem(scene: Scene, record: Record, free, bounds=None, terms=None,
                 rtol=1e-9, sigma_log_rate=SIGMA_LOG_RATE) -> Problem:
    """A checked ``Problem`` (SceneError or RecordError, one line, before any run)."""
    free = tuple(k.strip() for k in free.split(",")) if isinstance(free, str) else tuple(free)
    if not free:
        raise SceneError("--free: name at least one scene key to fit")
    if len(set(free)) != len(free):
        raise SceneError(f"--free {','.join(free)}: a key is listed twice")
    bounds = dict(bounds or {})
    for key in bounds:
        if key not in free:
            raise SceneError(f"--bounds {key}: not a free key; free: {', '.join(free)}")
    lo, hi = [], []
    for key in free:
        spec = SCHEMA.get(key)
        if spec is None:
            raise SceneError(f"--free {key}: unknown scene key")
        if spec.bounds is None:
            raise SceneError(f"--free {key}: not a number with a physical range "
                             f"({spec.allowed}); only such keys can be fitted")
        if key.split(".")[0] not in MODEL_SECTIONS or key in NOT_MODEL:
            raise SceneError(f"--free {key}: not a model key; only material, initial, loading "
                             "(but loading.duration) and effects keys can be fitted")
        if spec.used_when is not None and not spec.used_when[0](scene):
            raise SceneError(f"--free {key}: the scene does not use this key, so the record "
                             "cannot depend on it")
        a, b = bounds.get(key, spec.bounds)
        if not (math.isfinite(a) and math.isfinite(b) and spec.bounds[0] <= a < b
                <= spec.bounds[1]):
            raise SceneError(f"--bounds {key}={a!r}:{b!r}: need lo < hi within the key's "
                             f"range, {spec.allowed}")
        if not a <= scene[key] <= b:
            raise SceneError(f"scene key '{key}' = {scene[key]!r}: the start is outside its "
                             f"bounds {a!r}:{b!r}")
        lo.append(a)
        hi.append(b)
    if terms is None:  # the default misfit: μ(t), or the events of an event table
        terms = "events" if record.events is not None else "mu"
    if isinstance(terms, str):
        terms = parse_terms(terms)
    for name, w in dict(terms).items():
        if name not in TERMS or not (isinstance(w, (int, float)) and math.isfinite(w) and w > 0):
            raise SceneError(f"--misfit {name}={w!r}: terms are {', '.join(TERMS)}, each with a "
                             "weight > 0")
    if record.events is not None and set(terms) != {"events"}:
        raise RecordError(f"record '{record.path}': an event table has no μ(t); its only "
                          "misfit is --misfit events")
    if "slip_rate" in terms and (record.slip_rate is None or not np.abs(record.slip_rate).max() > 0):
        raise RecordError(f"record '{record.path}': --misfit slip_rate needs a slip_rate "
                          "column that is not all zero")
    T = scene["loading.duration"]
    end = float(record.t[-1] if record.events is None else record.events["t"][-1])
    if end > T * (1 + 1e-12):
        raise RecordError(f"record '{record.path}': it ends at t = {end!r} s, after "
                          f"the scene's loading.duration = {T!r} s")
    if not (isinstance(rtol, float) and 1e-13 <= rtol <= 1e-7):
        raise SceneError(f"--rtol {rtol!r}: must be from 1e-13 to 1e-7 (the Jacobian's "
                         f"differences of step {FD_STEP:g} need runs far more accurate)")
    if not (math.isfinite(sigma_log_rate) and sigma_log_rate > 0):
        raise SceneError(f"--sigma-log-rate {sigma_log_rate!r}: must be a number > 0")
    lo, hi = np.array(lo), np.array(hi)
    _order_bounds(scene, free, lo, hi)
    prob = Problem(scene.derive([("solver.rtol", rtol), ("solver.atol", rtol * 1e-3)]),
                   record, free, lo, hi, lo > 0, dict(terms), sigma_log_rate)
    if "events" in terms:
        prob.events = record_events(record)
        if not prob.events["t"].size:
            raise RecordError(f"record '{record.path}': --misfit events, but the record has no "
                              "stress drop (stzfield.diagnostics.stress_events)")
    if prob.m <= prob.n:
        raise RecordError(f"record '{record.path}': {prob.m} residuals for {prob.n} free "
                          "parameters; a fit needs more residuals than parameters")
    from .runner import fixed_grid_only, prepare

    fixed_grid_only(prob.scene, "a fit")
    prepare(prob.scene, allow_large=True)  # the checks a run of the start makes
    return prob


def _order_bounds(scene, free, lo, hi):
    """The scene's one ordering of two keys, χ̂0 < χ̂A, as a bound of the free one when the
    other is fixed (within 1e-6 of it): a trial point past it would be an invalid scene, a
    cliff of failed-run residuals in the misfit that the optimiser cannot see coming."""
    a, b = "material.chi_hat0", "material.chi_hatA"
    if a in free and b not in free:
        j = free.index(a)
        hi[j] = min(hi[j], max(scene[b] * (1 - 1e-6), scene[a]))
    elif b in free and a not in free:
        j = free.index(b)
        lo[j] = max(lo[j], min(scene[a] * (1 + 1e-6), scene[b]))


def parse_terms(text: str) -> dict:
    """'mu' or 'mu,events' or 'mu=1,slip_rate=0.5' → {term: weight}."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, w = part.partition("=")
        try:
            weight = float(w) if w else 1.0
        except ValueError:
            raise SceneError(f"--misfit {part}: the weight must be a number") from None
        if name not in TERMS:
            raise SceneError(f"--misfit {name}: unknown term; allowed: {', '.join(TERMS)}")
        if name in out:
            raise SceneError(f"--misfit {text}: {name} is listed twice")
        if not (math.isfinite(weight) and weight > 0):
            raise SceneError(f"--misfit {part}: the weight must be > 0")
        out[name] = weight
    if not out:
        raise SceneError("--misfit: name at least one term")
    return out


# ---------------------------------------------------------------------------------
# running the model
# ---------------------------------------------------------------------------------


def evaluate(scene: Scene, overrides, times, wall_limit=None, rates=True, extrema=False):
    """One run for the fit (a Dask task): (μ, slip rate) at ``times``, the extrema of μ
    (``runner.simulate``; None unless asked), the wall time, and the error text of a run
    that failed ('' if none)."""
    start = time.perf_counter()
    try:
        from .runner import simulate

        sim = simulate(scene.derive(overrides), times, wall_limit=wall_limit, rates=rates,
                       extrema=extrema)
        return (sim["mu"], sim["slip_rate"], sim.get("extrema"), time.perf_counter() - start,
                "")
    except (StzfieldError, TimeoutError, ArithmeticError) as err:  # a failed case, reported
        return None, None, None, time.perf_counter() - start, f"{type(err).__name__}: {err}"


class Evaluator:
    """Runs of the problem by their fitted coordinates x, cached (and saved to ``cache``
    as they come, so a fit run again replays them); in this process or on Dask workers."""

    def __init__(self, problem: Problem, workers: int = 0, scheduler: str | None = None,
                 cache: Path | None = None):
        self.problem = problem
        self.store: dict = {}
        self.runs = self.failed = 0
        self.from_disk, self.used_from_disk = set(), set()
        self.run_wall = 0.0
        self.wall_limit = None
        self.cache = Path(cache) if cache else None
        self.client = self.cluster = None
        self.key = _problem_key(problem)
        if self.cache and self.cache.exists():
            self._load()
        if scheduler or workers > 1:
            from .sweep import dask_client

            self.client, self.cluster = dask_client(scheduler, workers, processes=True)

    def _load(self):
        try:
            with np.load(self.cache, allow_pickle=False) as z:
                if str(z["key"]) != self.key:
                    return
                n, k = self.problem.times.size, z["x"].shape[0]
                if z["x"].shape != (k, self.problem.n) or z["mu"].shape != (k, n) or \
                        z["rate"].shape != (k, n) or z["ext"].shape[:2] != (k, 2) or \
                        z["ok"].shape != (k,):
                    return
                for x, mu, v, e, ok in zip(z["x"], z["mu"], z["rate"], z["ext"], z["ok"]):
                    e = e[:, np.isfinite(e[0])] if self.problem.record.events is not None \
                        else None
                    self.store[x.tobytes()] = (mu, v, e, "") if ok else \
                        (None, None, None, "cached failure")
                    self.from_disk.add(x.tobytes())
        except Exception:  # noqa: BLE001  a damaged cache is only a loss of time: start afresh
            self.store.clear()
            self.from_disk.clear()

    def save(self):
        if not self.cache or not self.store:
            return
        n = self.problem.times.size
        xs = np.array([np.frombuffer(k) for k in self.store])
        mu = np.array([v[0] if v[0] is not None else np.full(n, np.nan) for v in self.store.values()])
        rate = np.array([v[1] if v[1] is not None else np.full(n, np.nan) for v in self.store.values()])
        ok = np.array([v[0] is not None for v in self.store.values()])
        exts = [v[2] if v[2] is not None else np.empty((2, 0)) for v in self.store.values()]
        width = max(e.shape[1] for e in exts)
        ext = np.full((len(exts), 2, width), np.nan)
        for i, e in enumerate(exts):
            ext[i, :, :e.shape[1]] = e
        self.cache.parent.mkdir(parents=True, exist_ok=True)
        replace_file(self.cache, lambda tmp: np.savez(tmp, key=self.key, x=xs, mu=mu,
                                                      rate=rate, ext=ext, ok=ok), suffix=".npz")

    @property
    def record(self):
        return self.problem.record

    def __call__(self, xs: list) -> list:
        """(μ, slip rate, extrema, error) of each x."""
        xs = [np.asarray(x, dtype=float) for x in xs]
        todo = list({x.tobytes(): x for x in xs if x.tobytes() not in self.store}.values())
        self.used_from_disk |= {x.tobytes() for x in xs} & self.from_disk
        if todo:
            prob, t = self.problem, self.problem.times
            rates, ext = "slip_rate" in prob.terms, self.record.events is not None
            args = [(prob.scene, prob.overrides(x), t, self.wall_limit, rates, ext)
                    for x in todo]
            try:
                if self.client is not None:
                    from dask.distributed import as_completed

                    futures = self.client.map(evaluate, *zip(*args), pure=False)
                    index = {f.key: i for i, f in enumerate(futures)}
                    try:
                        for fut in as_completed(futures):
                            self._keep(todo[index[fut.key]], fut.result())
                    except BaseException:
                        self.client.cancel(futures)
                        raise
                else:
                    for x, a in zip(todo, args):
                        self._keep(x, evaluate(*a))
            finally:  # what finished is kept, also when interrupted
                self.save()
        return [self.store[x.tobytes()] for x in xs]

    @property
    def replayed_runs(self) -> int:
        """Runs of the cache file that this fit has used instead of running them."""
        return len(self.used_from_disk)

    def _keep(self, x, result):
        mu, v, ext, wall, err = result
        self.store[x.tobytes()] = (mu, v, ext, err)
        self.runs += 1
        self.failed += mu is None
        self.run_wall += wall
        if self.wall_limit is None and mu is not None:  # early rejection of runaways
            self.wall_limit = max(30.0, 50.0 * wall)

    def close(self):
        self.save()
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _problem_key(p: Problem) -> str:
    h = hashlib.sha256()
    rec = p.record
    data = [rec.t, rec.mu] if rec.events is None else list(rec.events.values())
    for part in (p.scene.to_toml(), repr(p.free), repr(p.terms), __version__,
                 *(np.asarray(a, dtype=float).tobytes() for a in data)):
        h.update(part if isinstance(part, bytes) else part.encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------
# least squares
# ---------------------------------------------------------------------------------


class Objective:
    """fun(x) and jac(x) for ``least_squares`` on an Evaluator, and their bookkeeping."""

    def __init__(self, problem: Problem, ev: Evaluator, fixed=None):
        self.p, self.ev = problem, ev
        self.fixed = fixed or {}  # index → x value (profiles)
        self.active = [j for j in range(problem.n) if j not in self.fixed]

    def full(self, xa):
        x = np.empty(self.p.n)
        for j, v in self.fixed.items():
            x[j] = v
        x[self.active] = xa
        return x

    def _r(self, out):
        mu, v, ext, err = out
        if mu is None:
            return np.full(self.p.m, PENALTY)
        return self.p.residuals({"mu": mu, "slip_rate": v, "extrema": ext})

    def fun(self, xa):
        return self._r(self.ev([self.full(xa)])[0])

    def jac(self, xa):
        x = self.full(xa)
        lo, hi = self.p.x_lo, self.p.x_hi
        pts, steps = [], []
        for j in self.active:
            d = FD_STEP * (1.0 if self.p.log[j] else max(abs(x[j]), 1e-3 * (hi[j] - lo[j])))
            up, dn = min(x[j] + d, hi[j]), max(x[j] - d, lo[j])
            a, b = x.copy(), x.copy()
            a[j], b[j] = up, dn
            pts += [a, b]
            steps.append((up, dn))
        outs = self.ev([x, *pts])
        r0 = self._r(outs[0])
        J = np.zeros((self.p.m, len(self.active)))
        for c, (up, dn) in enumerate(steps):
            oa, ob = outs[1 + 2 * c], outs[2 + 2 * c]
            ra = self._r(oa) if oa[0] is not None else None
            rb = self._r(ob) if ob[0] is not None else None
            j = self.active[c]
            if ra is not None and rb is not None:
                J[:, c] = _difference(r0, ra, rb, x[j], up, dn)
            elif ra is not None:
                J[:, c] = (ra - r0) / (up - x[j])
            elif rb is not None:
                J[:, c] = (r0 - rb) / (x[j] - dn)
        return J


def _difference(r0, ra, rb, x, up, dn):
    """∂r/∂x from r0 = r(x), ra = r(up), rb = r(dn), dn < x < up: the central difference,
    except for a residual whose two one-sided differences disagree by more than their mean
    (a jump or a kink between the points: an event that changes which sample or extremum
    is its peak, a run that gains or loses an event). There it is the one-sided difference
    of smaller magnitude: the side without the jump, whose size is the jump over the step.
    A jump of a residual inside a step of 1e-6 would otherwise enter as a slope of 1e5 and
    make the covariance claim a precision the misfit does not have."""
    central = (ra - rb) / (up - dn)
    if not (dn < x < up):
        return central
    fwd, bwd = (ra - r0) / (up - x), (r0 - rb) / (x - dn)
    smooth = np.abs(fwd - bwd) <= 0.5 * (np.abs(fwd) + np.abs(bwd))
    return np.where(smooth, central, np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd))


def _minimise(obj: Objective, x0, max_nfev, stop_cost=None):
    """``least_squares`` (trf) of obj from x0; with ``stop_cost`` it also stops at the first
    iterate whose cost ½|r|² is at or below it (status -2)."""
    from scipy.optimize import least_squares

    def reached(intermediate_result):
        if intermediate_result.cost <= stop_cost:
            raise StopIteration

    lo = obj.p.x_lo[obj.active]
    hi = obj.p.x_hi[obj.active]
    x0 = np.clip(x0, lo, hi)
    return least_squares(obj.fun, x0, jac=obj.jac, bounds=(lo, hi), method="trf",
                         x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12,
                         max_nfev=max_nfev, callback=None if stop_cost is None else reached)


def _starts(p: Problem, starts: int, spread: float, seed: int):
    from scipy.stats import qmc

    out = [p.start]
    if starts > 1:
        u = qmc.Sobol(p.n, seed=seed).random(starts - 1)
        w = np.where(p.log, math.log(spread), (spread - 1) * np.maximum(np.abs(p.start), 1e-12))
        out += list(np.clip(p.start + (2 * u - 1) * w, p.x_lo, p.x_hi))
    return out


@dataclass
class FitResult:
    """The fit: best values, uncertainties, correlation, profiles, starts, cost."""

    problem: Problem
    x: np.ndarray
    values: np.ndarray
    cost: float
    residuals: np.ndarray
    jac: np.ndarray
    cov_x: np.ndarray
    sigma_x: np.ndarray
    correlation: np.ndarray
    s2: float
    chi2_red: float
    weak: list
    constrained: list
    reasons: list
    starts: list
    profiles: dict
    runs: int
    failed: int
    wall: float
    run_wall: float
    model_mu: np.ndarray
    model_rate: np.ndarray
    converged: bool = True
    replayed: int = 0

    def interval(self, j, k=1.0):
        """θ_j at x̂_j ∓ k σ_j (its physical unit)."""
        a, b = self.x[j] - k * self.sigma_x[j], self.x[j] + k * self.sigma_x[j]
        return tuple(self.problem.values(np.full(self.problem.n, v))[j] for v in (a, b))

    def fitted_scene(self) -> Scene:
        """The scene with the fitted values (at the fit's tolerance): it reproduces the fit."""
        return self.problem.scene.derive(self.problem.overrides(self.x))


def _event_stage(p: Problem, events_first) -> Problem | None:
    """The problem on event metrics alone, to go first from each start (see ``fit``)."""
    if events_first is False or set(p.terms) == {"events"} or p.record.events is not None:
        return None
    events = record_events(p.record)
    if events["t"].size < (2 if events_first == "auto" else 1):
        return None
    return Problem(p.scene, p.record, p.free, p.lo, p.hi, p.log, {"events": 1.0},
                   p.sigma_log_rate, events)


def record_events(rec: Record) -> dict:
    """The record's stress peaks: times, μ, drops, their σ and σ_t (module docstring)."""
    from .diagnostics import stress_events

    if rec.events is not None:
        ev = dict(rec.events)
        ev["min_drop_abs"] = 0.5 * ev["drop"].min() / max(np.abs(ev["mu"]).max(), 1e-300)
        return ev
    noise = float(np.median(rec.sigma_mu)) if rec.sigma_mu is not None else noise_level(rec.mu)
    rel = EVENT_NOISE * noise / max(np.abs(rec.mu).max(), 1e-300)
    peaks, mins = stress_events(rec.t, rec.mu, min_drop_abs=rel)
    return {"t": rec.t[peaks], "mu": rec.mu[peaks], "drop": rec.mu[peaks] - rec.mu[mins],
            "sigma": rec.sigma_mu[peaks] if rec.sigma_mu is not None else 1.0,
            "sigma_t": float(np.median(np.diff(rec.t))), "min_drop_abs": rel}


def noise_level(mu) -> float:
    """The standard deviation of white noise on a sampled signal, from the median absolute
    second difference (robust to the signal itself where it is smooth on the samples)."""
    return float(np.median(np.abs(np.diff(mu, 2))) / 0.6745 / math.sqrt(6.0))


def check_options(starts=1, spread=2.0, workers=0, profile_points=8, max_nfev=120):
    """SceneError (before any run or file) for a bad option of ``fit``."""
    def whole(x, lo, hi):
        return isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi

    if not whole(starts, 1, 1000):
        raise SceneError(f"--starts {starts!r}: must be a whole number from 1 to 1000")
    if not (isinstance(spread, (int, float)) and math.isfinite(spread) and spread > 1):
        raise SceneError(f"--spread {spread!r}: must be a finite factor > 1")
    if not whole(workers, 0, 256):
        raise SceneError(f"--workers {workers!r}: must be a whole number from 0 to 256")
    if not whole(profile_points, 0, 100):
        raise SceneError(f"--profile-points {profile_points!r}: must be a whole number from 0 "
                         "to 100")
    if not whole(max_nfev, 1, 100000):
        raise SceneError(f"max_nfev {max_nfev!r}: must be a whole number from 1")


def fit(scene: Scene, record: Record, free, bounds=None, terms=None, starts=1, spread=2.0,
        workers=0, scheduler=None, rtol=1e-9, profile_points=8, max_nfev=120, seed=0,
        cache=None, progress=None, events_first="auto",
        sigma_log_rate=SIGMA_LOG_RATE) -> FitResult:
    """Fit the keys ``free`` of ``scene`` to ``record`` (module docstring). ``workers`` > 1
    runs on a local Dask cluster of that many processes (``scheduler``: an existing one);
    ``profile_points`` per parameter (0: none); ``cache``: the file of cached runs;
    ``max_nfev``: the optimiser's evaluations per start and stage (from their scenes'
    values the shipped records take 5-37 in the event stage and 7-43 in the μ stage).

    ``sigma_log_rate``: σ_v [decades] of the slip-rate term (``make_problem``).

    ``events_first``: from each start, first minimise the event misfit alone, then the
    requested one ("auto": where the record has at least two stress drops). μ(t) of a
    stick-slip record is a rugged function of the parameters (an event a little early
    mismatches every sample of its drop), so from a start some events off the μ misfit
    stalls in a local minimum; the event times and drops are smooth in them. The event
    stage ends where its χ² is at most its number of residuals (the events fit to their σ,
    so fitting them closer is fitting noise) or where it converges."""
    check_options(starts, spread, workers, profile_points, max_nfev)
    p = make_problem(scene, record, free, bounds, terms, rtol, sigma_log_rate)
    say = progress or (lambda msg: None)
    wall0 = time.perf_counter()
    ev = Evaluator(p, workers, scheduler, cache)
    try:
        staged = _event_stage(p, events_first)
        xs = _starts(p, starts, spread, seed)
        tried = _tasks(ev, _run_start, [(p, staged, x0, max_nfev) for x0 in xs])
        for i, st in enumerate(tried):
            say(f"start {i + 1}/{len(xs)}: " + (
                f"cost {st['cost']:.6g} after {st['nfev']} evaluations" if st["ok"] else
                f"the run fails; dropped ({st['error']})"))
        good = [s for s in tried if s["ok"]]
        if not good:
            raise SolverError("no start runs: " + "; ".join(s["error"] for s in tried))
        best = min(good, key=lambda s: s["cost"])
        obj = Objective(p, ev)
        x = best["x"]
        r = obj.fun(x)
        J = obj.jac(x)
        out = _uncertainty(p, x, r, J)
        profiles = _profiles(p, ev, x, out["sigma_x"], float(0.5 * r @ r), out["s2"],
                             profile_points, max_nfev, say) if profile_points else {}
        constrained, reasons = _verdicts(p, x, out["sigma_x"], profiles, out["chi2_red"])
        mu, rate = ev([x])[0][:2]
    finally:
        ev.close()
    return FitResult(p, x, p.values(x), float(0.5 * r @ r), r, J, out["cov"], out["sigma_x"],
                     out["corr"], out["s2"], out["chi2_red"], out["weak"], constrained,
                     reasons, tried, profiles, ev.runs, ev.failed, time.perf_counter() - wall0,
                     ev.run_wall, mu, rate, best["converged"], ev.replayed_runs)


def _tasks(ev: Evaluator, fn, arglist) -> list:
    """``fn(*args, ev)`` for each args: on the fit's own Evaluator, or with workers one Dask
    task each, on an Evaluator of the task primed with the runs so far; their new runs are
    merged into ``ev`` (and its cache)."""
    if ev.client is None or len(arglist) < 2:
        return [fn(*args, ev) for args in arglist]
    store = ev.client.scatter([dict(ev.store)], broadcast=True)[0]  # one object
    results = ev.client.gather([ev.client.submit(_task, fn, args, store, pure=False)
                                for args in arglist])
    for _, runs, failed, new in results:
        ev.store.update(new)
        ev.runs += runs
        ev.failed += failed
    ev.save()
    return [r[0] for r in results]


def _task(fn, args, store):
    """One Dask task of ``_tasks``: (fn's result, runs, failed runs, the new runs by key)."""
    ev = Evaluator(args[0])
    ev.store.update(store)
    out = fn(*args, ev)
    return out, ev.runs, ev.failed, {k: v for k, v in ev.store.items() if k not in store}


def _run_start(p: Problem, staged, x0, max_nfev, ev):
    """One start: its entry of ``tried``. A start whose run fails is dropped (early
    rejection)."""
    start, first = x0, ev([x0])[0]
    if first[0] is None:
        entry = {"start": p.values(start), "ok": False, "error": first[3]}
    else:
        nfev = 0
        if staged is not None:  # done once the events fit to their σ: χ² ≤ their number
            pre = _minimise(Objective(staged, ev), x0, max_nfev, stop_cost=0.5 * staged.m)
            x0, nfev = pre.x, pre.nfev
        res = _minimise(Objective(p, ev), x0, max_nfev)
        entry = {"start": p.values(start), "ok": True, "x": res.x, "cost": float(res.cost),
                 "nfev": int(res.nfev + nfev), "status": res.message,
                 "converged": bool(res.status > 0)}
    return entry


def _limits(p: Problem) -> np.ndarray:
    """What 'constrained' means per coordinate: 1σ within a factor 2 (ln 2 on ln θ), or a
    quarter of the bounds on a linear one."""
    return np.where(p.log, math.log(2.0), 0.25 * (p.hi - p.lo))


def _uncertainty(p: Problem, x, r, J):
    """Covariance s²(JᵀJ)⁻¹ through the SVD of J in coordinates scaled by ``_limits``; a
    direction without curvature (singular value below 1e-10 of the largest) has infinite
    variance, and every direction whose 1σ exceeds 1 in those units is reported weak."""
    m, n = J.shape
    w = p.weight_vector()
    ru = r / w  # the misfit weights set the balance of terms, not the noise: χ² without them
    chi2_red = float(ru @ ru / max(m - n, 1))
    s2 = 1.0 if sigma_given(p) else chi2_red
    L = _limits(p)
    JL = J * L
    U, S, Vt = np.linalg.svd(JL, full_matrices=False)
    flat = S <= 1e-10 * max(S.max(), 1e-300)
    inv = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, S) ** 2)
    a_inv = (Vt.T * inv) @ Vt
    # the weighted estimator's covariance A⁻¹ (JᵀW²J) A⁻¹, A = JᵀJ of the weighted J:
    # (JᵀJ)⁻¹ of the unweighted J when all weights are equal
    cov_u = s2 * a_inv @ (JL.T * w ** 2) @ JL @ a_inv
    sigma_dir = np.where(flat, np.inf, np.sqrt(np.abs(np.einsum("ki,ij,kj->k", Vt, cov_u, Vt))))
    cov = cov_u * np.outer(L, L)
    for k in np.flatnonzero(flat):
        hit = np.abs(Vt[k]) > 1e-8
        cov[np.ix_(hit, hit)] = np.inf
    sig = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)
    weak = [{"direction": Vt[k] * L, "sigma": float(sigma_dir[k]),
             "text": _combination(p, Vt[k] * L)} for k in range(n) if sigma_dir[k] > 1.0]
    return {"cov": cov, "sigma_x": sig, "corr": corr, "s2": s2, "chi2_red": chi2_red,
            "weak": weak}


def _combination(p: Problem, v) -> str:
    v = v / np.abs(v).max()
    v = v if v[np.flatnonzero(np.abs(v) >= 0.05)[0]] > 0 else -v  # the first term positive
    parts = []
    for c, key, lg in zip(v, p.free, p.log):
        if abs(c) < 0.05:
            continue
        name = f"ln {key}" if lg else key
        parts.append(f"{'-' if c < 0 else '+'} {abs(c):.2f} {name}")
    text = " ".join(parts)
    return text[2:] if text.startswith("+ ") else text


def _profile_point(p: Problem, j, xj, x_hat, max_nfev, ev):
    """The misfit minimised over every key but j, with x_j fixed (its cost)."""
    obj = Objective(p, ev, fixed={j: xj})
    if not obj.active:
        r = obj.fun(np.empty(0))
        return float(0.5 * r @ r)
    return float(_minimise(obj, x_hat[obj.active], max_nfev).cost)


def _profiles(p, ev, x, sigma_x, cost, s2, k, max_nfev, say):
    """Δχ² = 2(cost - cost_min)/(s² w̄²) at k points per parameter, re-minimised over the
    others (w̄² the mean squared misfit weight: exact for equal weights)."""
    w2 = float(np.mean(p.weight_vector() ** 2))
    out = {}
    tasks = []
    for j in range(p.n):
        cap = math.log(4.0) if p.log[j] else 0.25 * (p.hi[j] - p.lo[j])
        w = min(3 * sigma_x[j], cap) if np.isfinite(sigma_x[j]) else cap
        w = max(w, 1e-6 * (1.0 if p.log[j] else max(abs(x[j]), 1e-12)))
        grid = np.linspace(x[j] - w, x[j] + w, k + 1)
        grid = np.unique(np.clip(np.r_[grid, x[j]], p.x_lo[j], p.x_hi[j]))
        out[p.free[j]] = {"x": grid, "values": np.exp(grid) if p.log[j] else grid,
                          "delta_chi2": np.zeros(grid.size)}
        tasks += [(j, g) for g in grid]
    say(f"profiles: {len(tasks)} re-minimisations")
    costs = _tasks(ev, _profile_point, [(p, j, g, x, max_nfev) for j, g in tasks])
    for (j, g), c in zip(tasks, costs):
        prof = out[p.free[j]]
        i = int(np.flatnonzero(prof["x"] == g)[0])
        prof["delta_chi2"][i] = 2.0 * (c - cost) / (s2 * w2)
    return out


def sigma_given(p: Problem) -> bool:
    """Whether the record gives the σ of every term of the misfit: μ(t) with ``sigma_mu``, an
    event table with its σ_t and σ; not the events of a sampled μ(t), whose σ_t is its
    sample interval, nor the slip rate, whose σ_v is assumed."""
    known = {"mu": p.record.sigma_mu is not None, "slip_rate": False,
             "events": p.record.events is not None}
    return all(known[t] for t in p.terms)


def misfit_off(p: Problem, chi2_red: float) -> str:
    """With σ given: '' if χ²/(m - n) is within 4 standard deviations (√(2/(m - n))) of 1,
    as noise alone makes it, else 'above' (a model that does not fit, or σ too small: the
    1σ ranges mean nothing) or 'below' (σ larger than the record's scatter: they are too
    wide)."""
    band = 4.0 * math.sqrt(2.0 / max(p.m - p.n, 1))
    if not sigma_given(p) or abs(chi2_red - 1.0) <= band:
        return ""
    return "above" if chi2_red > 1.0 else "below"


def _verdicts(p, x, sigma_x, profiles, chi2_red=1.0):
    """Constrained or not, and why not, per free key (module docstring)."""
    constrained, reasons = [], []
    limits = _limits(p)
    bad_fit = misfit_off(p, chi2_red) == "above"  # below: σ ranges too wide, reported above
    for j, key in enumerate(p.free):
        why = []
        if bad_fit:
            why.append(f"the model does not fit the record within its σ (χ²/(m − n) = "
                       f"{chi2_red:.3g}), so σ is not to be trusted")
        if not np.isfinite(sigma_x[j]):
            why.append("no curvature: the record does not depend on it")
        elif sigma_x[j] > limits[j]:
            why.append((f"1σ is a factor {math.exp(sigma_x[j]):.3g}" if sigma_x[j] < 20 else
                        "1σ is a factor above 1e8") if p.log[j] else
                       f"1σ = {sigma_x[j]:.3g}, more than a quarter of its bounds")
        prof = profiles.get(key)
        if prof is not None:
            xs, d = prof["x"], prof["delta_chi2"]
            flat = [side for side, part in (("low", d[xs < x[j]]), ("high", d[xs > x[j]]))
                    if not (part.size and part.max() >= 1.0)]
            if flat:
                why.append(f"its profile stays below Δχ² = 1 on the {' and '.join(flat)} side "
                           f"of the scan ({prof['values'][0]:.4g} … {prof['values'][-1]:.4g})")
            if d.min() < -0.01:
                i = int(np.argmin(d))
                why.append(f"its profile found a lower misfit (Δχ² = {d[i]:.3g} at "
                           f"{prof['values'][i]:.6g}): the fit is not at the minimum")
        constrained.append(not why)
        reasons.append("; ".join(why))
    return constrained, reasons


def _not_converged(res) -> str:
    out = "" if res.converged else (
        "**The optimiser stopped at its evaluation limit (max_nfev) without converging: "
        "the values and uncertainties below are not those of an optimum.** ")
    lower = [k for k, pr in res.profiles.items() if pr["delta_chi2"].min() < -0.01]
    if lower:
        out += (f"**The profile of {', '.join(lower)} found a lower misfit than the fit: it is "
                "not at the minimum (more --starts, or start from that point).** ")
    off = misfit_off(res.problem, res.chi2_red)
    if off == "above":
        out += (f"**χ²/(m − n) = {res.chi2_red:.3g} with the record's σ: the model does not fit "
                "the record (a key that should be free, another scene, or σ too small); the 1σ "
                "ranges below assume that it does.** ")
    elif off == "below":
        out += (f"**χ²/(m − n) = {res.chi2_red:.3g} with the record's σ, far below 1: the "
                "record scatters less than its σ says (σ too large, or its noise correlated), "
                "so the 1σ ranges below are too wide.** ")
    return out


# ---------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------


def summary(res: FitResult) -> dict:
    """The numbers of a fit as plain JSON-able values."""
    p = res.problem
    rows = []
    for j, key in enumerate(p.free):
        lo, hi = res.interval(j)
        rows.append({"key": key, "unit": SCHEMA[key].unit, "value": float(res.values[j]),
                     "start": float(p.scene[key]), "sigma_x": float(res.sigma_x[j]),
                     "coordinate": "ln" if p.log[j] else "linear",
                     "one_sigma": [float(lo), float(hi)],
                     "bounds": [float(p.lo[j]), float(p.hi[j])],
                     "constrained": bool(res.constrained[j]), "why_not": res.reasons[j],
                     "true": _true(p.record).get(key)})
    return {"stzfield_version": __version__, "record": p.record.path, "scene": p.scene.name,
            "converged": res.converged,
            "free": rows, "cost": res.cost, "chi2_red": res.chi2_red, "s2": res.s2,
            "residuals": int(p.m), "terms": p.terms, "rtol": p.scene["solver.rtol"],
            "correlation": np.where(np.isfinite(res.correlation), res.correlation, None).tolist(),
            "weak_combinations": [{"combination": w["text"], "sigma": w["sigma"]} for w in res.weak],
            "starts": [{"start": s["start"].tolist(), "ok": s["ok"],
                        **({"value": p.values(s["x"]).tolist(), "cost": s["cost"],
                            "nfev": s["nfev"]} if s["ok"] else {"error": s["error"]})}
                       for s in res.starts],
            "runs": res.runs + res.replayed, "runs_now": res.runs,
            "runs_from_cache": res.replayed, "failed_runs": res.failed, "wall_time_s": res.wall,
            "run_wall_time_s": res.run_wall}


def _true(record: Record) -> dict:
    text = record.meta.get("true", "")
    out = {}
    for part in filter(None, (s.strip() for s in text.split(","))):
        k, _, v = part.partition("=")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            pass
    return out


def report_text(res: FitResult) -> str:
    """A markdown report of a fit."""
    s = summary(res)
    p = res.problem
    why = "no σ given" if p.record.sigma_mu is None else "the slip rate's σ_v is assumed"
    noise = "" if res.s2 == 1.0 else (f" ({why}: the noise is estimated from the fit, "
                                      f"s = {math.sqrt(res.s2):.3g})")
    runs = (f"{res.runs + res.replayed} runs ({res.runs} run now, {res.replayed} replayed from "
            f"the cache of an earlier, interrupted call; {res.failed} failed)" if res.replayed
            else f"{res.runs} runs ({res.failed} failed)")
    terms = ", ".join(f"{k} × {w:g}" for k, w in p.terms.items())
    lines = [f"# Fit of `{p.scene.name}` to `{Path(p.record.path).name}`", "",
             f"{_not_converged(res)}{p.m} residuals ({terms}), {p.n} free keys, cost ½Σr² = "
             f"{res.cost:.6g}, χ²/(m − n) = {res.chi2_red:.4g}{noise}. {runs}, "
             f"{res.wall:.1f} s wall{' in this call' if res.replayed else ''} "
             f"({res.run_wall:.1f} s in runs), solver rtol {p.scene['solver.rtol']:g}.", "",
             "| key | fitted | 1σ range | start | bounds (searched) | true | constrained |",
             "|---|---|---|---|---|---|---|"]
    for row in s["free"]:
        true = "" if row["true"] is None else f"{row['true']:.6g}"
        ok = "yes" if row["constrained"] else f"**no**: {row['why_not']}"
        lines.append(f"| `{row['key']}` [{row['unit']}] | {row['value']:.6g} | "
                     f"{row['one_sigma'][0]:.4g} … {row['one_sigma'][1]:.4g} | "
                     f"{row['start']:.4g} | {row['bounds'][0]:.4g} … {row['bounds'][1]:.4g} | "
                     f"{true} | {ok} |")
    lines += ["", "Correlation of the fitted coordinates:", "",
              "| | " + " | ".join(f"`{k}`" for k in p.free) + " |",
              "|---|" + "---|" * p.n]
    for j, k in enumerate(p.free):
        lines.append(f"| `{k}` | " + " | ".join("—" if not np.isfinite(c) else f"{c:+.3f}"
                                                for c in res.correlation[j]) + " |")
    if res.weak:
        lines += ["", "Combinations the record does not constrain (within a factor 2 at 1σ):", ""]
        lines += [f"- {w['text']} (1σ = {w['sigma']:.3g})" for w in res.weak]
    lines += ["", "Starts:", "", "| start | result | cost | evaluations |", "|---|---|---|---|"]
    for st in s["starts"]:
        start = ", ".join(f"{v:.4g}" for v in st["start"])
        if st["ok"]:
            lines.append(f"| {start} | {', '.join(f'{v:.6g}' for v in st['value'])} | "
                         f"{st['cost']:.6g} | {st['nfev']} |")
        else:
            lines.append(f"| {start} | failed: {st['error']} | | |")
    return "\n".join(lines) + "\n"


def _finite(obj):
    """JSON has no inf or NaN: they become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_fit(res: FitResult, out_dir, overwrite=False) -> list[Path]:
    """fit.md, fit.json, fit.png and fitted.toml (the fitted scene) in ``out_dir``."""
    from .output import check_result_folder
    from .plots import plot_fit

    out = Path(out_dir)
    check_result_folder(out, NAMES, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / n for n in NAMES]
    paths[0].write_text(report_text(res))
    paths[1].write_text(json.dumps(_finite(summary(res)), indent=1))
    plot_fit(res, paths[2])
    sc = res.fitted_scene()
    paths[3].write_text(f"# fitted by stzfield {__version__} to {res.problem.record.path}\n"
                        + sc.to_toml(only_given=True))
    return paths


NAMES = ("fit.md", "fit.json", "fit.png", "fitted.toml")
CACHE = "fit_runs.npz"
