"""The sampler stores the extrema of μ and the peaks of the slip rate, also where they fall
on a step boundary (each step's continuous extension then has its critical point just
outside its own interval)."""

import math

import numpy as np
import pytest

import stzfield
from stzfield.accuracy import measures
from stzfield.output import read_output
from stzfield.sampling import Sampler
from stzfield import stepper


class Writer:
    def __init__(self):
        self.t = []

    def append(self, t, y, gpl, g, p, profile=True):
        self.t.append(t)


class Model:
    """One 'cell'; y = [μ', μ, slip] (μ' where χ would be), γ̇pl = -μ' (as in the model,
    where μ̇ = (G/p)(v/h - ⟨γ̇pl⟩): the slip rate peaks where μ' is smallest)."""

    h, vibrated = 1.0, False

    class layout:
        mu = staticmethod(lambda y: y[1])

    def slip_rate(self, g, y):
        return self.h * float(np.mean(g))

    def plastic_rate(self, y, rho=None, t=None):
        return np.array([-y[0]])

    def pressure(self, t):
        return 1.0


class Vib:
    rho = g = staticmethod(lambda t: 0.0)


class Steps:
    """A fake integrator over steps [0, 1], [1, 2], ..., μ on each step a given cubic in θ."""

    def __init__(self, cubics):
        self.cubics, self.t_bound, self.at_break = cubics, float(len(cubics)), False
        self.t = 0.0
        self.y = self._y(0, 0.0)

    def _y(self, i, th):
        c = self.cubics[min(i, len(self.cubics) - 1)]
        return np.array([c[1] + 2 * c[2] * th + 3 * c[3] * th**2,
                         c[0] + c[1] * th + c[2] * th**2 + c[3] * th**3, 0.0])

    def advance(self, i):
        self.i, self.t_old, self.t = i, float(i), float(i + 1)
        self.y_old, self.y = self._y(i, 0.0), self._y(i, 1.0)

    def mu_cubic(self):
        return self.cubics[self.i]

    def interpolate(self, t):
        return self._y(self.i, t - self.t_old)

    def plastic_rate_now(self):
        return None


def sampled(cubics):
    w = Writer()
    s = Sampler(w, Model(), Vib(), dt=100.0, mu_step=10.0, log_rate_step=100.0)
    integ = Steps(cubics)
    for i in range(len(cubics)):
        integ.advance(i)
        s(integ)
    return w.t


def test_a_stress_peak_on_a_step_boundary_is_stored():
    # μ = θ on [0, 1], then 1 - θ on [1, 2]: the peak is t = 1, inside neither step
    assert sampled([(0.0, 1.0, 0.0, 0.0), (1.0, -1.0, 0.0, 0.0)]) == [1.0, 2.0]


def test_a_slip_rate_peak_on_a_step_boundary_is_stored():
    # μ = 1 - θ²/2, then 1/2 - θ + θ²/2: μ falls, μ'' < 0 up to t = 1 and > 0 after it, so
    # μ' (-1 at the boundary from both sides) is smallest at t = 1
    assert sampled([(1.0, 0.0, -0.5, 0.0), (0.5, -1.0, 0.5, 0.0)]) == [1.0, 2.0]


def test_no_extra_sample_where_nothing_happens_at_the_boundary():
    assert sampled([(0.0, 1.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)]) == [2.0]
    assert sampled([(1.0, -1.0, -0.5, 0.0), (-0.5, -2.0, -0.5, 0.0)]) == [2.0]


def test_every_peak_slip_rate_converges_with_the_tolerance(tmp_path):
    """paper_fig3_p45 at rtol 1e-9 has an event whose peak slip rate fell on a step
    boundary and was read 2.8e-4 low; against the run at a tenth of the tolerances every
    event's stored peak slip rate must agree to about the tolerance."""
    runs = []
    for rtol, atol in (("1e-9", "1e-12"), ("1e-10", "1e-13")):  # the reference preset, its companion
        scene = stzfield.load_scene("paper_fig3_p45", [f"solver.rtol={rtol}", f"solver.atol={atol}"])
        out = stzfield.run(scene, tmp_path / f"{rtol}.h5", progress=False)
        runs.append(measures(read_output(out)))
    a, b = runs
    keys = [k for k in a if k.endswith("peak_slip_rate")]
    assert len(keys) == 80 and all(k in b for k in keys)
    worst = max(abs(a[k][0] - b[k][0]) / abs(b[k][0]) for k in keys)
    assert worst < 1e-6 and math.isfinite(worst)


def test_a_checkpoint_without_the_boundary_state_still_resumes(tmp_path, monkeypatch):
    """Files of stzfield 0.3.0 carry four sampler entries in their checkpoint, not six: such
    a file (made here by rewriting a new one's checkpoint the old way) resumes and ends
    complete, equal to the uninterrupted run up to the samples the missing state decides."""
    import zlib

    import h5py
    from interrupts import sigterm_run

    from stzfield.output import SLOTS

    scene = stzfield.load_scene("paper_fig4_unvibrated")
    ref = read_output(stzfield.run(scene, tmp_path / "ref.h5", progress=False))
    out = tmp_path / "cut.h5"
    sigterm_run(monkeypatch, scene, out, lambda k, integ: k == 400)
    old = [s for s in SLOTS if s not in ("sample_end_slope", "sample_end_trend")]
    with h5py.File(out, "r+") as f:
        rows, names = f["checkpoint"][()], f["checkpoint"].attrs["slots"].split(",")
        keep = [names.index(s) for s in old] + list(range(len(names), rows.shape[1]))
        new = rows[:, keep]
        for row in new:
            row[1] = 0.0
            row[1] = zlib.crc32(row.tobytes())
        del f["checkpoint"]
        f.create_dataset("checkpoint", data=new).attrs["slots"] = ",".join(old)
    info = stzfield.file_info(out)
    assert info["status"] == "interrupted" and np.isnan(info["checkpoint"].sampler[4])
    stzfield.run(resume=out, progress=False)
    d = read_output(out)
    assert d["attrs"]["status"] == "complete"
    np.testing.assert_array_equal(d["t"][-1], ref["t"][-1])
    np.testing.assert_allclose(d["mu"][-1], ref["mu"][-1], rtol=0, atol=0)


@pytest.mark.parametrize("name,over,least", [
    ("paper_fig3_p45", ["solver.rtol=1e-9", "solver.atol=1e-12"], 1),
    ("shear_band_h1mm", ["grid.n=32", "loading.duration=0.006"], 0)])
def test_every_boundary_sample_is_an_extremum_of_its_neighbours(tmp_path, monkeypatch, name,
                                                                 over, least):
    """Each sample the boundary rule adds is a local extremum of μ or a local maximum of
    the slip rate among the stored samples beside it (the extensions are only continuous
    across steps: their μ'' alone had added samples where the rate fell straight through,
    on the band scene)."""
    from stzfield import sampling

    added, now = [], {}
    rule, check, call = (sampling.peak_at_start, sampling.Sampler._rate_peak_at,
                         sampling.Sampler.__call__)

    def spy_rule(*args):
        kind = rule(*args)
        if kind == 1:
            added.append(now["t0"])
        return kind

    def spy_check(self, integ, t0, t1):
        ok = check(self, integ, t0, t1)
        if ok:
            added.append(t0)
        return ok

    def tracked(self, integ):
        now["t0"] = integ.t_old
        call(self, integ)

    monkeypatch.setattr(sampling, "peak_at_start", spy_rule)
    monkeypatch.setattr(sampling.Sampler, "_rate_peak_at", spy_check)
    monkeypatch.setattr(sampling.Sampler, "__call__", tracked)
    monkeypatch.setattr(stepper.Stepper, "usable", lambda self: False)  # spied in Python
    scene = stzfield.load_scene(name, over)
    d = read_output(stzfield.run(scene, tmp_path / "b.h5", progress=False))
    t, mu, rate = d["t"], d["mu"], d["slip_rate"]
    assert len(added) >= least
    for t0 in added:
        i = int(np.flatnonzero(t == t0)[0])
        extremum = (mu[i] - mu[i - 1]) * (mu[i] - mu[i + 1]) > 0
        rate_peak = rate[i] >= rate[i - 1] and rate[i] >= rate[i + 1]
        assert extremum or rate_peak, (t0, mu[i - 1:i + 2], rate[i - 1:i + 2])


def test_a_non_finite_plastic_rate_is_never_stored():
    """(Found with a vibration schedule of g = 1e200, now refused by the scene: the sample
    at the switch was stored with γ̇pl all NaN, and the failed file read as damaged.)"""
    from stzfield.errors import SolverError

    w = Writer()
    s = Sampler(w, Model(), Vib(), dt=100.0, mu_step=10.0, log_rate_step=100.0)
    with pytest.raises(SolverError, match="not finite"):
        s.store(1.0, np.array([0.0, 0.5, 0.0]), gpl=np.array([np.nan]))
    assert w.t == []
