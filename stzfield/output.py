"""HDF5 output: one file per run, written incrementally, marked complete at the end.

Layout (SI units; each dataset carries a ``units`` attribute):

    t          [s]        (nt,)      sample times
    mu         [-]        (nt,)      stress ratio μ = s/p
    slip_rate  [m/s]      (nt,)      h ⟨γ̇pl⟩
    slip       [m]        (nt,)      ∫ slip_rate dt (integrated with the state)
    z          [m]        (nz,)      cell centres across the layer
    chi        [-]        (nt, nz)   compactivity χ(z, t)
    gamma_pl   [1/s]      (nt, nz)   plastic strain rate γ̇pl(z, t)
    rho_profile [-]       (nz,)      ρ_w f(z);  rho_factor [-] (nt,): g(t);
                                     ρ(z, t) = rho_profile · rho_factor
    band_center [m], band_width [m], localization_index [-], peak_to_mean [-]   (nt,)
                                     localization diagnostics of γ̇pl(z) (``diagnostics``)
    attrs: scene (full scene as TOML, defaults filled in), version, dependencies (JSON of
           the library versions), status
           ('running', 'complete' or 'failed'), error, solver_* statistics
           (steps, rejected, nfev, njev, nlu, nsolve, wall_time).

Samples are flushed in batches in HDF5 SWMR mode, so a file whose run is killed stays
readable and holds every flushed sample; only a file with status 'complete' is a
finished run, and ``run(..., resume=True)`` continues an unfinished one.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import h5py
import numpy as np

from . import __version__, diagnostics
from .laws import plastic_rate_array

UNITS = {"t": "s", "mu": "1", "slip_rate": "m/s", "slip": "m", "z": "m", "chi": "1",
         "gamma_pl": "1/s", "rho_profile": "1", "rho_factor": "1", **diagnostics.UNITS}
SERIES = ("t", "mu", "slip_rate", "slip", "rho_factor", *diagnostics.NAMES)


def _dependency_versions() -> str:
    """Versions of the libraries that shape the numbers (JSON), for reproducing a run."""
    import json
    import platform
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("numpy", "scipy", "numba", "py-pde", "h5py", "scikit-sundae"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return json.dumps(out)


class OutputWriter:
    """Appends samples (t, y) to the HDF5 file of one run.

    The file is written in HDF5's single-writer/multiple-reader (SWMR) mode: it stays
    consistent and readable (also by ``read_output`` while the run goes on) if the process
    is killed at any moment. Samples reach the file in batches (``batch`` samples or
    ``flush_seconds`` of wall time, whichever comes first); ``status`` is set to
    'complete' or 'failed' only by ``finish``. ``resume=True`` reopens an unfinished file
    and appends to it.
    """

    def __init__(self, path, scene, model, vibration, batch=512, flush_seconds=2.0, resume=False):
        self.path = Path(path)
        self.model = model
        self.vib = vibration
        self.batch, self.flush_seconds = batch, flush_seconds
        self.buf: list = []
        self.last_flush = time.monotonic()
        n = model.n
        # A file killed in SWMR-write mode cannot be reopened for writing without h5clear;
        # a resumed run therefore copies it into a new file that replaces it atomically.
        old = read_output(self.path) if resume else None
        target = self.path.with_name(self.path.name + ".resume") if resume else self.path
        target.parent.mkdir(parents=True, exist_ok=True)
        self.f = f = h5py.File(target, "w", libver="latest")
        for name in SERIES:
            f.create_dataset(name, (0,), maxshape=(None,), chunks=(1024,), dtype="f8")
        for name in ("chi", "gamma_pl"):
            f.create_dataset(name, (0, n), maxshape=(None, n), dtype="f8",
                             chunks=(max(1, min(1024, 65536 // n)), n))
        f["z"] = (np.arange(n) + 0.5) * model.h / n
        f["rho_profile"] = vibration.rho_w * vibration.profile
        for name, unit in UNITS.items():
            f[name].attrs["units"] = unit
        if old is not None:
            for key, value in old["attrs"].items():
                f.attrs[key] = value
            for name in (*SERIES, "chi", "gamma_pl"):
                if name in old:
                    f[name].resize(old["t"].size, axis=0)
                    f[name][:] = old[name]
        f.attrs["scene"] = scene.to_toml()
        f.attrs["scene_name"] = scene.name
        f.attrs["version"] = __version__
        f.attrs["dependencies"] = _dependency_versions()
        f.attrs["status"] = "running"
        f.attrs["error"] = ""
        self.count = f["t"].shape[0]
        f.flush()
        if resume:
            os.replace(target, self.path)
        self.f.swmr_mode = True

    def append(self, t, y):
        """Buffer the sample (t, y), with γ̇pl evaluated at ρ(z, t) of that time; returns
        its slip rate h⟨γ̇pl⟩ [m/s]."""
        n = self.model.n
        rho = self.vib.rho(t)
        gpl = plastic_rate_array(y[n], y[:n], rho, self.model.P, np.empty(n))
        self.buf.append((t, y.copy(), gpl, self.vib.g(t)))
        if len(self.buf) >= self.batch or time.monotonic() - self.last_flush > self.flush_seconds:
            self.flush()
        return self.model.h * gpl.mean()

    def flush(self):
        self.last_flush = time.monotonic()
        if not self.buf:
            return
        m, n = self.model, self.model.n
        k = len(self.buf)
        t = np.array([b[0] for b in self.buf])
        Y = np.array([b[1] for b in self.buf])
        G = np.array([b[2] for b in self.buf])
        cols = {"t": t, "mu": Y[:, n], "slip_rate": m.h * G.mean(axis=1), "slip": Y[:, n + 1],
                "rho_factor": np.array([b[3] for b in self.buf]),
                "chi": Y[:, :n], "gamma_pl": G, **diagnostics.localization_series(G, m.h)}
        for name, data in cols.items():
            ds = self.f[name]
            ds.resize(self.count + k, axis=0)
            ds[self.count:] = data
        # "t" last: a reader that sees a sample time sees its whole sample
        for name in (*cols.keys() - {"t"}, "t"):
            self.f[name].flush()
        self.count += k
        self.buf.clear()

    def finish(self, status, stats, error=""):
        """Flush, close, then write solver statistics and the final status."""
        self.flush()
        self.f.close()
        with h5py.File(self.path, "r+") as f:
            for key, value in stats.items():
                f.attrs[f"solver_{key}"] = value
            f.attrs["error"] = error
            f.attrs["status"] = status


def last_state(path):
    """(scene TOML, scene name, t, y, status, solver stats) of a run's last sample."""
    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        n = f["t"].shape[0]
        if n == 0:
            raise ValueError(f"{path}: no samples stored, nothing to resume")
        k = n - 1
        y = np.r_[f["chi"][k], f["mu"][k], f["slip"][k]]
        stats = {k[7:]: v for k, v in f.attrs.items() if k.startswith("solver_")}
        return f.attrs["scene"], f.attrs["scene_name"], float(f["t"][k]), y, f.attrs["status"], stats


class Sampler:
    """Decides which states to store: a regular grid in time, every step where μ or
    log10(slip rate) moved by more than a threshold, and each extremum of μ (stress
    peaks and minima, located on the integrator's continuous extension)."""

    def __init__(self, writer, dt, dmu, dlog_rate):
        self.w = writer
        self.dt, self.dmu, self.dlog = dt, dmu, dlog_rate
        self.k = 1  # next regular sample at k·dt
        self.last_t = -math.inf
        self.last_mu = None
        self.last_lr = None

    def _log_rate(self, y):
        return _log10_rate(self.w.model.plastic_rate(y).mean() * self.w.model.h)

    def start_after(self, t):
        """Continue the regular grid after time t (for resumed runs)."""
        self.k = math.floor(t / self.dt + 1e-9) + 1
        self.last_t = t

    def store(self, t, y):
        if t <= self.last_t:
            return
        self.last_t = t
        self.last_lr = _log10_rate(self.w.append(t, y))
        self.last_mu = y[self.w.model.n]

    def __call__(self, integ):
        n = self.w.model.n
        t0, t1 = integ.t_old, integ.t
        times = []
        while self.k * self.dt <= t1 * (1 + 1e-12):
            tk = min(self.k * self.dt, t1)
            if tk > t0:
                times.append(tk)
            self.k += 1
        # extrema of the cubic μ(θ) on this step
        c0, c1, c2, c3 = integ.interpolate_mu_coefficients()
        for th in _critical_points(c1, 2.0 * c2, 3.0 * c3):
            times.append(t0 + th * (t1 - t0))
        for t in sorted(times):
            self.store(t, integ.interpolate(t) if t < t1 else integ.y)
        y = integ.y
        if t1 >= integ.t_bound or getattr(integ, "at_break", False):
            self.store(t1, y)  # the final state and each switching time are stored
        if self.last_t >= t1:
            return
        if abs(y[n] - self.last_mu) >= self.dmu or abs(self._log_rate(y) - self.last_lr) >= self.dlog:
            self.store(t1, y)


def _log10_rate(rate):
    return math.log10(max(abs(rate), 1e-300))


def _critical_points(a, b, c):
    """Roots in (0, 1) of a + b θ + c θ² (the derivative of the μ cubic)."""
    if c == 0.0:
        return [-a / b] if b != 0.0 and 0.0 < -a / b < 1.0 else []
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return []
    sq = math.sqrt(disc)
    q = -0.5 * (b + math.copysign(sq, b))  # roots q/c and a/q without cancellation
    roots = [q / c] + ([a / q] if q != 0.0 else [])
    return sorted(r for r in roots if 0.0 < r < 1.0)


def read_output(path) -> dict:
    """All datasets and attributes of an output file as numpy arrays and strings."""
    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        n = f["t"].shape[0]  # datasets may be longer than t while a writer appends
        out = {k: (f[k][:n] if f[k].ndim and k not in ("z", "rho_profile") else f[k][()]) for k in f.keys()}
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return out
