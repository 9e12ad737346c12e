"""The sampler stores the extrema of μ and the peaks of the slip rate, also where they fall
on a step boundary (each step's continuous extension then has its critical point just
outside its own interval)."""

import math

import numpy as np

import stzfield
from stzfield.accuracy import measures
from stzfield.output import read_output
from stzfield.sampling import Sampler


class Writer:
    def __init__(self):
        self.t = []

    def append(self, t, y, gpl, g, p, profile=True):
        self.t.append(t)


class Model:
    """One 'cell'; y = [χ, μ, slip], μ read from y[1], γ̇pl = 1 - μ (so h⟨γ̇pl⟩ peaks where μ
    is smallest, and the sampler's own rate thresholds stay quiet)."""

    h, vibrated = 1.0, False

    class layout:
        mu = staticmethod(lambda y: y[1])

    def mean(self, g):
        return float(np.mean(g))

    def plastic_rate(self, y, rho=None, t=None):
        return np.array([1.0 - y[1]])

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
        return np.array([1.0, c[0] + c[1] * th + c[2] * th**2 + c[3] * th**3, 0.0])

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
    old = [s for s in SLOTS if s not in ("sample_end_slope", "sample_end_curvature")]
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
