"""HDF5 output: one file per run, written incrementally, marked complete at the end.

Layout (SI units; each dataset carries a ``units`` attribute):

    t          [s]        (nt,)      sample times
    mu         [-]        (nt,)      stress ratio μ = s/p
    slip_rate  [m/s]      (nt,)      h ⟨γ̇pl⟩
    slip       [m]        (nt,)      ∫ slip_rate dt (integrated with the state)
    z          [m]        (nz,)      cell centres across the layer
    chi        [-]        (nt, nz)   compactivity χ(z, t)
    gamma_pl   [1/s]      (nt, nz)   plastic strain rate γ̇pl(z, t)
    band_center [m], band_width [m], localization_index [-], peak_to_mean [-]   (nt,)
                                     localization diagnostics of γ̇pl(z) (``diagnostics``)
    attrs: scene (full scene as TOML, defaults filled in), version, status
           ('running', 'complete' or 'failed'), error, solver_* statistics
           (steps, rejected, nfev, njev, nlu, nsolve, wall_time).

Samples are flushed in batches, so a file whose run is killed holds every flushed
sample; only a file with status 'complete' is a finished run.
"""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np

from . import __version__, diagnostics

UNITS = {"t": "s", "mu": "1", "slip_rate": "m/s", "slip": "m", "z": "m", "chi": "1",
         "gamma_pl": "1/s", **diagnostics.UNITS}
SERIES = ("t", "mu", "slip_rate", "slip", *diagnostics.NAMES)


class OutputWriter:
    """Appends samples (t, y, γ̇pl) to the HDF5 file of one run."""

    def __init__(self, path, scene, model, batch=64):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.model = model
        self.batch = batch
        self.buf: list = []
        n = model.n
        with h5py.File(self.path, "w") as f:
            for name in SERIES:
                f.create_dataset(name, (0,), maxshape=(None,), chunks=(1024,), dtype="f8")
            for name in ("chi", "gamma_pl"):
                f.create_dataset(name, (0, n), maxshape=(None, n), dtype="f8",
                                 chunks=(max(1, min(1024, 65536 // n)), n))
            f["z"] = (np.arange(n) + 0.5) * model.h / n
            for name, unit in UNITS.items():
                f[name].attrs["units"] = unit
            f.attrs["scene"] = scene.to_toml()
            f.attrs["scene_name"] = scene.name
            f.attrs["version"] = __version__
            f.attrs["status"] = "running"
            f.attrs["error"] = ""
        self.count = 0

    def append(self, t, y):
        self.buf.append((t, y.copy()))
        if len(self.buf) >= self.batch:
            self.flush()

    def flush(self):
        if not self.buf:
            return
        m, n = self.model, self.model.n
        k = len(self.buf)
        t = np.array([b[0] for b in self.buf])
        Y = np.array([b[1] for b in self.buf])
        G = np.array([m.plastic_rate(y) for y in Y])
        cols = {"t": t, "mu": Y[:, n], "slip_rate": m.h * G.mean(axis=1), "slip": Y[:, n + 1],
                "chi": Y[:, :n], "gamma_pl": G, **diagnostics.localization_series(G, m.h)}
        with h5py.File(self.path, "r+") as f:
            for name, data in cols.items():
                ds = f[name]
                ds.resize(self.count + k, axis=0)
                ds[self.count:] = data
        self.count += k
        self.buf.clear()

    def finish(self, status, stats, error=""):
        self.flush()
        with h5py.File(self.path, "r+") as f:
            for key, value in stats.items():
                f.attrs[f"solver_{key}"] = value
            f.attrs["error"] = error
            f.attrs["status"] = status


class Sampler:
    """Decides which states to store: a regular grid in time, every step where μ or
    log10(slip rate) moved by more than a threshold, and each extremum of μ (stress
    peaks and minima, located on the integrator's continuous extension)."""

    def __init__(self, writer, dt, dmu, dlog_rate):
        self.w = writer
        self.dt, self.dmu, self.dlog = dt, dmu, dlog_rate
        self.next_t = 0.0
        self.last_mu = None
        self.last_lr = None

    def _log_rate(self, y):
        g = self.w.model.plastic_rate(y).mean() * self.w.model.h
        return math.log10(max(abs(g), 1e-300))

    def store(self, t, y):
        self.w.append(t, y)
        self.last_mu = y[self.w.model.n]
        self.last_lr = self._log_rate(y)

    def __call__(self, integ):
        n = self.w.model.n
        t0, t1 = integ.t_old, integ.t
        times = []
        while self.next_t <= t1:
            if self.next_t > t0 or (self.next_t == t0 == 0.0):
                times.append(self.next_t)
            self.next_t += self.dt
        # extrema of the cubic μ(θ) on this step
        c0, c1, c2, c3 = integ.interpolate_mu_coefficients()
        for th in np.roots([3 * c3, 2 * c2, c1]) if abs(c3) + abs(c2) > 0 else []:
            if np.isreal(th) and 0.0 < th.real < 1.0:
                times.append(t0 + th.real * (t1 - t0))
        for t in sorted(times):
            self.store(t, integ.interpolate(t) if t < t1 else integ.y)
        y = integ.y
        if times and times[-1] == t1:
            return
        if abs(y[n] - self.last_mu) >= self.dmu or abs(self._log_rate(y) - self.last_lr) >= self.dlog:
            self.store(t1, y)


def read_output(path) -> dict:
    """All datasets and attributes of an output file as numpy arrays and strings."""
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in f.keys()}
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    return out
