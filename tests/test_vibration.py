"""Depth-varying vibration: profiles, schedules, χ̃(ρ), switching, ρ → 0 in the layer."""

import functools

import numpy as np
import pytest
import reference

import stzfield
from stzfield.output import read_output
from stzfield.scene import SceneError
from stzfield.vibration import Vibration


def run(tmp_path, name="r", **sections):
    scene = stzfield.make_scene(sections, name=name)
    return read_output(stzfield.run(scene, tmp_path / f"{name}.h5", progress=False)), scene


WINDOWS = [[0.002, 0.005], [0.009, 0.013]]


def _switched(t):
    return 5e-4 if any(a <= t < b for a, b in WINDOWS) else 0.0


@functools.cache
def _switched_reference():  # plain Python Radau: about 30 s, shared by both grids
    return reference.solve(0.016, v=0.24, p=45e6, rho=_switched, breaks=np.ravel(WINDOWS))


@pytest.mark.parametrize("n", [1, 16])
def test_switched_uniform_vibration_matches_independent_ode(tmp_path, n):
    """Uniform ρ(z) switched on and off (paper Fig. 3 style) is the homogeneous model."""
    vib = {"enabled": True, "rho": 5e-4, "schedule": "windows", "windows": WINDOWS}
    d, _ = run(tmp_path, grid={"n": n}, loading={"duration": 0.016, "v": 0.24, "p": 45e6},
               effects={"vibration": vib}, solver={"rtol": 1e-8, "atol": 1e-11})
    ref_mu = _switched_reference().sol(d["t"])[0]
    assert np.max(np.abs(d["mu"] - ref_mu)) < 1e-3
    assert np.all(np.ptp(d["chi"], axis=1) == 0)
    for t_sw in np.ravel(WINDOWS):  # a sample exactly at every switch
        assert np.any(d["t"] == t_sw)
    g = d["rho_factor"]
    assert np.all(g[(d["t"] >= 0.002) & (d["t"] < 0.005)] == 1)
    assert np.all(g[d["t"] < 0.002] == 0)


def test_ramp_matches_independent_ode(tmp_path):
    """ρ(t) ramped linearly: exercises the ∂f/∂t terms of the Rosenbrock stages."""
    pts = [[0.0, 0.0], [0.004, 1.0], [0.008, 0.2]]
    vib = {"enabled": True, "rho": 1e-3, "schedule": "ramp", "points": pts}
    d, _ = run(tmp_path, loading={"duration": 0.01}, effects={"vibration": vib},
               solver={"rtol": 1e-8, "atol": 1e-11})
    rho = lambda t: 1e-3 * np.interp(t, [0, 0.004, 0.008], [0, 1, 0.2])  # noqa: E731
    sol = reference.solve(0.01, rho=rho, breaks=[0.004, 0.008])
    assert np.max(np.abs(d["mu"] - sol.sol(d["t"])[0])) < 1e-3
    assert np.any(d["t"] == 0.004) and np.any(d["t"] == 0.008)


def test_zero_intensity_is_exactly_the_unvibrated_run(tmp_path):
    a, _ = run(tmp_path, "a", grid={"n": 4}, loading={"duration": 0.008})
    b, _ = run(tmp_path, "b", grid={"n": 4}, loading={"duration": 0.008},
               effects={"vibration": {"enabled": True, "rho": 0.0, "profile": "bottom"}})
    for k in ("t", "mu", "chi", "gamma_pl", "slip"):
        np.testing.assert_array_equal(a[k], b[k])


def test_long_attenuation_length_approaches_uniform(tmp_path):
    """Before the first slip event the difference to uniform vibration falls as h/L. In
    the event the uniform state is unstable, and the O(h/L) depth variation seeds a band,
    so there only the typical (median) difference keeps falling as h/L."""
    common = dict(grid={"n": 8}, loading={"duration": 0.006}, solver={"rtol": 1e-8})
    uni, _ = run(tmp_path, "u", effects={"vibration": {"enabled": True, "rho": 1e-3}}, **common)
    t = np.linspace(0, 0.006, 600)
    before = t < 0.003  # the first event starts at ~3.3 ms
    pre, med = [], []
    for L in (1e-2, 1e-1, 1.0):
        d, _ = run(tmp_path, f"L{L}", effects={"vibration": {
            "enabled": True, "rho": 1e-3, "profile": "bottom", "length": L}}, **common)
        e = np.abs(np.interp(t, d["t"], d["mu"]) - np.interp(t, uni["t"], uni["mu"]))
        pre.append(e[before].max())
        med.append(np.median(e))
    for errs in (pre, med):
        assert 5 < errs[0] / errs[1] < 20 and 5 < errs[1] / errs[2] < 20, errs
    assert pre[2] < 1e-4


def test_output_sampling_does_not_change_results(tmp_path):
    vib = {"enabled": True, "rho": 5e-4, "schedule": "windows", "windows": WINDOWS}
    common = dict(grid={"n": 4}, loading={"duration": 0.014}, effects={"vibration": vib})
    a, _ = run(tmp_path, "a", output={"dt": 1e-4}, **common)
    b, _ = run(tmp_path, "b", output={"dt": 3.7e-6, "dmu": 1e-3}, **common)
    assert a["attrs"]["solver_steps"] == b["attrs"]["solver_steps"]
    np.testing.assert_array_equal(a["chi"][-1], b["chi"][-1])
    assert a["mu"][-1] == b["mu"][-1]
    common_t = np.intersect1d(a["t"], b["t"])
    assert common_t.size >= 5  # switches, final time
    ia, ib = np.searchsorted(a["t"], common_t), np.searchsorted(b["t"], common_t)
    np.testing.assert_array_equal(a["mu"][ia], b["mu"][ib])


def test_rho_from_zero_to_strong_within_one_layer(tmp_path):
    """ρ(z) from 1e-2 at the wall through 1e-8 to exactly 0 in half the layer, stiffly
    through slip events (a table profile, with diffusion so that the cells interact)."""
    table = tmp_path / "f.txt"
    table.write_text("0 1\n4e-4 1e-6\n5e-4 0\n1e-3 0\n")
    vib = {"enabled": True, "rho": 1e-2, "profile": "table", "profile_table": str(table)}
    d, scene = run(tmp_path, grid={"n": 64}, loading={"duration": 0.012},
                   effects={"vibration": vib, "diffusion": {"enabled": True, "length": 3e-5}})
    rho = d["rho_profile"]
    assert rho.max() > 9e-3 and np.count_nonzero(rho == 0) >= 31 and rho[rho > 0].min() < 1e-8
    assert d["attrs"]["status"] == "complete"
    for k in ("mu", "chi", "gamma_pl", "slip_rate"):
        assert np.all(np.isfinite(d[k]))
    assert np.all(d["chi"] > 0)
    assert d["slip_rate"].max() > 10 * 0.1  # it went through a slip event


def test_rho_spanning_decades_to_zero_through_events(tmp_path):
    """ρ(z) = 1e-2 e^{-z/L} with L = h/30: 1e-2 at the wall, ~1e-15 at the far wall."""
    vib = {"enabled": True, "rho": 1e-2, "profile": "bottom", "length": 1e-3 / 30}
    d, _ = run(tmp_path, grid={"n": 32}, loading={"duration": 0.012}, effects={"vibration": vib})
    assert d["rho_profile"].min() < 1e-14 and d["rho_profile"].max() > 5e-3
    assert np.all(np.isfinite(d["gamma_pl"])) and np.all(d["chi"] > 0)


def test_profiles_and_chi_tilde_table(tmp_path):
    def vib(**kw):
        scene = stzfield.make_scene({"grid": {"n": 10}, "effects": {"vibration": {
            "enabled": True, "rho": 1e-3, **kw}}})
        return Vibration(scene)

    z = (np.arange(10) + 0.5) * 1e-4
    np.testing.assert_allclose(vib(profile="bottom", length=2e-4).rho(0), 1e-3 * np.exp(-z / 2e-4))
    np.testing.assert_allclose(vib(profile="top", length=2e-4).rho(0),
                               1e-3 * np.exp(-(1e-3 - z) / 2e-4))
    both = vib(profile="both", length=2e-4).rho(0)
    np.testing.assert_allclose(both, both[::-1])
    f = tmp_path / "f.txt"
    f.write_text("0 1\n1e-3 0\n")
    np.testing.assert_allclose(vib(profile="table", profile_table=str(f)).rho(0), 1e-3 * (1 - z / 1e-3))
    f.write_text("0 1\n1e-3 -1\n")
    with pytest.raises(SceneError, match="profile_table"):
        vib(profile="table", profile_table=str(f))
    v = vib(chi_tilde_table=[[1e-4, 0.30], [1e-3, 0.25], [1e-2, 0.21]])
    np.testing.assert_allclose(1 / v.inv_chi_tilde(np.array([1e-4, 1e-3, 1e-2])), [0.30, 0.25, 0.21])
    r = np.geomspace(1e-6, 1, 200)
    chi = 1 / v.inv_chi_tilde(r)
    assert np.all(np.diff(chi) <= 1e-15)  # monotone (PCHIP), decreasing like the data
    assert chi[0] == 0.30 and chi[-1] == 0.21  # constant beyond the ends
    assert np.isfinite(v.inv_chi_tilde(np.zeros(3))).all()


def test_schedules():
    def sched(**kw):
        return Vibration(stzfield.make_scene({"effects": {"vibration": {
            "enabled": True, "rho": 1e-3, **kw}}}))

    w = sched(schedule="windows", windows=WINDOWS)
    assert [w.g(t) for t in (0.0, 0.002, 0.0049, 0.005, 0.01, 0.013)] == [0, 1, 1, 0, 1, 0]
    assert w.breaks(0, 0.02) == [0.002, 0.005, 0.009, 0.013]
    assert w.breaks(0.003, 0.01) == [0.005, 0.009]
    s = sched(schedule="steps", points=[[0.001, 0.5], [0.003, 2.0]])
    assert [s.g(t) for t in (0.0, 0.001, 0.002, 0.003, 1.0)] == [0, 0.5, 0.5, 2.0, 2.0]
    assert s.segment(0.0015)[2] == 0.0  # g constant on the segment: no time dependence
    r = sched(schedule="ramp", points=[[0.0, 0.0], [0.002, 1.0], [0.004, 1.0]])
    assert r.g(0.001) == pytest.approx(0.5) and r.segment(0.0)[2] != 0.0 and r.segment(0.003)[2] == 0.0
    with pytest.raises(SceneError, match="windows"):
        sched(schedule="windows")
    with pytest.raises(SceneError, match="points"):
        sched(schedule="ramp", points=[[0.002, 1.0], [0.001, 0.0]])
