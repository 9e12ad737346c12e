"""Loading schedules v(t) and the loading stiffness (stzfield.loading): against independent
solutions of the homogeneous equations with the same schedule, the slip identity, exact
resume across a step, and bad schedules refused."""

import functools
import math

import numpy as np
import pytest
import reference
from interrupts import sigterm_run

import stzfield
from stzfield.scene import SceneError

T = 0.02
BASE = {"loading": {"duration": T}, "solver": {"rtol": 1e-9, "atol": 1e-12}}


def scene_with(**loading):
    return stzfield.make_scene({**BASE, "loading": {**BASE["loading"], **loading}})


def run(scene, tmp_path, name):
    return stzfield.read_output(stzfield.run(scene, tmp_path / f"{name}.h5", progress=False))


@pytest.mark.parametrize("schedule", ["steps", "ramp"])
def test_a_single_segment_schedule_is_constant_loading_to_the_bit(tmp_path, schedule):
    const = run(scene_with(), tmp_path, "const")
    sched = run(scene_with(schedule=schedule, points=[[0.0, 0.1]]), tmp_path, schedule)
    for key in ("t", "mu", "chi", "slip", "slip_rate"):
        np.testing.assert_array_equal(sched[key], const[key])


def _v_step(t):
    return 0.1 if t < 0.006 else (1.0 if t < 0.012 else 0.0)


CASES = {  # scene loading keys, v(t) for the reference, its breaks, stiffness
    "velocity step and hold": ({"schedule": "steps", "points": [[0.006, 1.0], [0.012, 0.0]]},
                               _v_step, (0.006, 0.012), None),
    "ramp": ({"schedule": "ramp", "points": [[0.008, 0.5], [0.014, 0.02]]},
             lambda t: float(np.interp(t, [0, 0.008, 0.014], [0.1, 0.5, 0.02])), (0.008, 0.014),
             None),
    "sinusoid": ({"oscillation_amplitude": 0.05, "oscillation_period": 2e-3},
                 lambda t: 0.1 + 0.05 * math.sin(2 * math.pi * t / 2e-3), (), None),
    "soft machine": ({"stiffness": 0.5 * 109e6 / 1e-3}, 0.1, (), 0.5 * 109e6 / 1e-3),
}


@pytest.mark.parametrize("case", CASES)
def test_schedules_match_an_independent_solution(tmp_path, case):
    """N = 1: μ(t) against scipy's Radau on the paper's two ODEs with the same v(t) and
    stiffness (tests/reference.py), and the slip identity s = ∫v dt - (p/k)(μ - μ(0))."""
    keys, v, breaks, k = CASES[case]
    d = run(scene_with(**keys), tmp_path, "run")
    assert d["attrs"]["status"] == "complete"
    sol = reference.solve(T, v=v, breaks=breaks, k=k)
    np.testing.assert_allclose(d["mu"], sol.sol(d["t"])[0], rtol=0, atol=2e-5)
    assert np.max(np.abs(d["chi"][:, 0] - sol.sol(d["t"])[1])) < 2e-5
    vt = np.vectorize(v) if callable(v) else (lambda t: np.full_like(t, v))
    fine = np.linspace(0, T, 400001)  # the switching times are nodes: the midpoint rule is
    mid = 0.5 * (fine[1:] + fine[:-1])  # exact on steps and ramps
    disp = np.interp(d["t"], fine, np.r_[0.0, np.cumsum(vt(mid) * np.diff(fine))])
    kk = k or 109e6 / 1e-3
    np.testing.assert_allclose(d["slip"], disp - 40e6 / kk * (d["mu"] - d["mu"][0]), rtol=0,
                               atol=1e-9 + 1e-6 * np.abs(d["slip"]).max())


def test_every_switch_of_both_schedules_is_a_sample(tmp_path):
    """Velocity steps and vibration windows together: the integrator stops at the union of
    their switching times, and each is a sample."""
    scene = stzfield.make_scene({**BASE, "loading": {**BASE["loading"], "schedule": "steps",
                                                     "points": [[0.006, 1.0], [0.012, 0.0]]},
                                 "effects": {"vibration": {"enabled": True, "rho": 1e-3,
                                                           "schedule": "windows",
                                                           "windows": [[0.004, 0.009]]}}})
    d = run(scene, tmp_path, "s")
    assert d["attrs"]["status"] == "complete"
    for tb in (0.004, 0.006, 0.009, 0.012):
        assert np.min(np.abs(d["t"] - tb)) == 0.0


def test_default_stiffness_is_g_over_h():
    from stzfield.runner import build_model

    a = build_model(scene_with())
    b = build_model(scene_with(stiffness=109e6 / 1e-3))
    assert b.G_p == pytest.approx(a.G_p, rel=1e-14)


def test_a_layer_with_a_velocity_step_stays_uniform_and_homogeneous(tmp_path):
    keys = {"schedule": "steps", "points": [[0.006, 1.0]]}
    one = run(scene_with(**keys), tmp_path, "one")
    many = run(stzfield.make_scene({**BASE, "loading": {**BASE["loading"], **keys},
                                    "grid": {"n": 16},
                                    "effects": {"diffusion": {"enabled": True, "D0": 1e-6}},
                                    "solver": {"rtol": 1e-7}}), tmp_path, "many")
    assert np.all(np.ptp(many["chi"], axis=1) == 0)
    common, i, j = np.intersect1d(one["t"], many["t"], return_indices=True)  # regular samples
    assert common.size > 900
    np.testing.assert_allclose(many["mu"][j], one["mu"][i], rtol=0, atol=1e-4)


def test_resume_across_a_velocity_step_is_exact(tmp_path, monkeypatch):
    scene = scene_with(schedule="steps", points=[[0.006, 1.0], [0.012, 0.0]])
    scene = scene.derive([("solver.rtol", 1e-6), ("solver.atol", 1e-9)])
    ref = run(scene, tmp_path, "ref")
    half = ref["attrs"]["solver_steps"] // 2
    sigterm_run(monkeypatch, scene, tmp_path / "cut.h5", lambda k, integ: k == half)
    stzfield.run(resume=tmp_path / "cut.h5", progress=False)
    got = stzfield.read_output(tmp_path / "cut.h5")
    for key in ("t", "mu", "chi", "slip"):
        np.testing.assert_array_equal(got[key], ref[key])


@pytest.mark.parametrize("keys,words", [
    ({"schedule": "steps"}, ["loading.points", "needs at least one"]),
    ({"schedule": "steps", "points": [[0.01, 1.0], [0.005, 0.0]]},
     ["loading.points", "strictly increasing"]),
    ({"schedule": "ramp", "points": [[0.03, 1.0]]}, ["loading.points", "loading.duration = 0.02"]),
    ({"schedule": "steps", "points": [[0.01, 500.0]]}, ["loading.points", "100 m/s"]),
    ({"points": [[0.01, 1.0]]}, ["loading.points", "set but not used", "loading.schedule"]),
    ({"oscillation_period": 1e-3 * 2}, ["loading.oscillation_period", "set but not used"]),
    ({"stiffness": -1.0}, ["loading.stiffness", "-1.0", "from 0"]),
    ({"schedule": "steps", "points": [[0.0005, 1.0], [0.0005000000000000001, 0.5]]},
     ["loading.points", "at least 1e-9 × loading.duration"]),
    ({"schedule": "steps", "points": [[1e-20, 1.0]]}, ["loading.points", "from t = 0"]),
    ({"schedule": "sine"}, ["loading.schedule", "'sine'", "'constant', 'steps', 'ramp'"]),
])
def test_bad_schedules_are_refused_before_compute(keys, words):
    with pytest.raises(SceneError) as err:
        scene_with(**keys)
    for w in words:
        assert w in str(err.value)


# ---------------------------------------------------------------------------------
# normal-stress steps
# ---------------------------------------------------------------------------------

P_STEP = {"p_schedule": "steps", "p_points": [[0.008, 60e6]]}


def test_a_normal_stress_step_keeps_the_shear_stress_and_matches_an_independent_solution(
        tmp_path):
    """p: 40 → 60 MPa at 8 ms. The reference solves the paper's equations at 40 MPa to the
    step, multiplies μ by 40/60 (the shear stress μp is continuous) and goes on at 60 MPa
    (τ(p) and G/p change with it)."""
    d = run(scene_with(**P_STEP), tmp_path, "p")
    tb = 0.008
    first = reference.solve(tb, p=40e6)
    mu_b, chi_b = first.sol(tb)
    second = reference.solve(T - tb, p=60e6, mu0=mu_b * 40 / 60, chi0=chi_b)
    t, mu = d["t"], d["mu"]
    before, after = t <= tb, t > tb
    np.testing.assert_allclose(mu[before], first.sol(t[before])[0], rtol=0, atol=2e-5)
    np.testing.assert_allclose(mu[after], second.sol(t[after] - tb)[0], rtol=0, atol=1e-4)
    np.testing.assert_array_equal(d["p"], np.where(t <= tb, 40e6, 60e6))
    # the shear stress right after the step differs from the one at it by the elastic
    # loading in between, G/h v δt, not by a jump
    i = int(np.flatnonzero(t == tb)[0])
    ds = mu[i + 1] * d["p"][i + 1] - mu[i] * d["p"][i]
    assert abs(ds) <= 1.01 * 109e6 / 1e-3 * 0.1 * (t[i + 1] - t[i]) + 1.0


def test_a_layer_under_a_normal_stress_step_is_the_homogeneous_model(tmp_path):
    one = run(scene_with(**P_STEP), tmp_path, "one")
    many = run(stzfield.make_scene({**BASE, "loading": {**BASE["loading"], **P_STEP},
                                    "grid": {"n": 8}, "solver": {"rtol": 1e-9}}), tmp_path, "many")
    assert np.all(np.ptp(many["chi"], axis=1) == 0)
    common, i, j = np.intersect1d(one["t"], many["t"], return_indices=True)
    np.testing.assert_allclose(many["mu"][j], one["mu"][i], rtol=0, atol=1e-5)


def test_resume_exactly_at_a_normal_stress_step(tmp_path, monkeypatch):
    """Interrupted at the sample of the step itself (the state before the jump): the resumed
    run applies the jump once and equals the uninterrupted run bit for bit."""
    scene = scene_with(**P_STEP).derive([("solver.rtol", 1e-6), ("solver.atol", 1e-9)])
    ref = run(scene, tmp_path, "ref")
    sigterm_run(monkeypatch, scene, tmp_path / "cut.h5",
                lambda k, integ: getattr(integ, "at_break", False))
    assert stzfield.file_info(tmp_path / "cut.h5")["t_reached"] == 0.008
    stzfield.run(resume=tmp_path / "cut.h5", progress=False)
    got = stzfield.read_output(tmp_path / "cut.h5")
    for key in ("t", "mu", "chi", "slip", "p"):
        np.testing.assert_array_equal(got[key], ref[key])


@pytest.mark.parametrize("keys,words", [
    ({"p_schedule": "steps"}, ["loading.p_points", "needs at least one"]),
    ({"p_schedule": "steps", "p_points": [[0.0, 50e6]]}, ["loading.p_points", "t > 0"]),
    ({"p_schedule": "steps", "p_points": [[0.01, -5e6]]}, ["loading.p_points", "1000 <= p"]),
    ({"p_schedule": "steps", "p_points": [[0.02, 50e6]]},
     ["loading.p_points", "loading.duration = 0.02"]),
    ({"p_schedule": "ramp", "p_points": [[0.01, 50e6], [0.01, 30e6]]},
     ["loading.p_points", "strictly increasing"]),
    ({"p_schedule": "ramp", "p_points": [[0.01, 0.0]]}, ["loading.p_points", "1000 <= p"]),
    ({"p_schedule": "oscillation"}, ["loading.p_schedule", "'ramp'"]),
    ({"p_points": [[0.01, 50e6]]}, ["loading.p_points", "set but not used"]),
])
def test_bad_normal_stress_schedules_are_refused(keys, words):
    with pytest.raises(SceneError) as err:
        scene_with(**keys)
    for w in words:
        assert w in str(err.value)


def test_events_are_found_on_the_shear_stress_under_a_normal_stress_step():
    """μ drops by a third when p steps from 40 to 60 MPa at constant shear stress: not a
    slip event (events are found on μ p(t)/p(0))."""
    from stzfield.diagnostics import event_stress, slip_events

    t = np.linspace(0, 1e-2, 1001)
    s = 0.3 + 10 * t  # shear stress / 40 MPa, loading steadily
    p = np.where(t < 5e-3, 40e6, 60e6)
    d = {"t": t, "mu": s * 40e6 / p, "p": p, "slip_rate": np.zeros_like(t),
         "slip": np.zeros_like(t)}
    np.testing.assert_allclose(event_stress(d), s, rtol=1e-14)
    assert slip_events(d)["n_events"] == 0
    assert slip_events({**d, "p": np.full_like(t, 40e6)})["n_events"] == 1  # μ alone would


P_RAMP = {"p_schedule": "ramp", "p_points": [[0.005, 50e6], [0.012, 30e6]]}


def _p_ramp(t):
    return float(np.interp(t, [0.0, 0.005, 0.012], [40e6, 50e6, 30e6]))


@functools.cache
def _p_ramp_reference():
    return reference.solve(T, p=_p_ramp, breaks=(0.005, 0.012))


@pytest.mark.parametrize("method", ["rodas4", "bdf", "cvode-sparse",  # pde-rk: 80 s at N = 1
                                    pytest.param("pde-rk", marks=pytest.mark.slow)])
def test_a_normal_stress_ramp_matches_an_independent_shear_stress_solution(tmp_path, method):
    """p: 40 → 50 MPa over 5 ms, down to 30 MPa at 12 ms, then constant, across stick-slip.
    The reference integrates the shear stress σ = μp (σ̇ = k(v - hγ̇pl), μ = σ/p(t), τ(p(t)))
    instead of μ, so it has no -μṗ/p term to get wrong; the stored p is p(t), and the slip
    obeys s = ∫v dt - (σ - σ(0))/k."""
    scene = scene_with(**P_RAMP).derive([("solver.method", method)])
    d = run(scene, tmp_path, method)
    assert d["attrs"]["status"] == "complete"
    ref = _p_ramp_reference().sol(d["t"])
    tol = {"rodas4": 2e-5, "pde-rk": 3e-4}.get(method, 1e-4)  # as every_method_follows_a_ramp
    np.testing.assert_allclose(d["mu"], ref[0], rtol=0, atol=tol)
    assert np.max(np.abs(d["chi"][:, 0] - ref[1])) < tol
    np.testing.assert_allclose(d["p"], np.vectorize(_p_ramp)(d["t"]), rtol=1e-12)
    sigma = d["mu"] * d["p"]
    np.testing.assert_allclose(d["slip"], 0.1 * d["t"] - (sigma - sigma[0]) / (109e6 / 1e-3),
                               rtol=0, atol=1e-9 + 1e-6 * np.abs(d["slip"]).max())


def test_a_layer_under_a_normal_stress_ramp_is_the_homogeneous_model(tmp_path):
    one = run(scene_with(**P_RAMP), tmp_path, "one")
    many = run(stzfield.make_scene({**BASE, "loading": {**BASE["loading"], **P_RAMP},
                                    "grid": {"n": 8}}), tmp_path, "many")
    assert np.all(np.ptp(many["chi"], axis=1) == 0)
    common, i, j = np.intersect1d(one["t"], many["t"], return_indices=True)
    assert common.size > 100
    np.testing.assert_allclose(many["mu"][j], one["mu"][i], rtol=0, atol=1e-5)


def test_a_flat_normal_stress_ramp_is_constant_loading(tmp_path):
    """A ramp whose points all equal loading.p has p1 = 0 on every segment: the constant
    path to the tolerance (not to the bit: the integrator stops at the switching time, as
    for any schedule, and its steps before it change)."""
    const = run(scene_with(), tmp_path, "const")
    flat = run(scene_with(p_schedule="ramp", p_points=[[0.01, 40e6]]), tmp_path, "flat")
    common, i, j = np.intersect1d(const["t"], flat["t"], return_indices=True)
    assert common.size > 500
    np.testing.assert_allclose(flat["mu"][j], const["mu"][i], rtol=0, atol=1e-5)
    assert np.all(flat["p"] == 40e6)


@functools.cache
def _v_ramp_reference():
    return reference.solve(T, v=lambda t: float(np.interp(t, [0, 0.015], [0.0, 0.8])),
                           breaks=(0.015,))


@pytest.mark.parametrize("method", ["rodas4", "bdf", "radau", "lsoda", "cvode", "cvode-sparse"])
def test_every_method_follows_a_ramp(tmp_path, method):
    """A ramp from rest: μ is quadratic in t while the layer is jammed, so methods whose
    stored samples lie between steps must interpolate better than linearly."""
    sol = _v_ramp_reference()
    scene = stzfield.make_scene({"loading": {"duration": T, "schedule": "ramp",
                                             "points": [[0.0, 0.0], [0.015, 0.8]]},
                                 "solver": {"method": method, "rtol": 1e-9, "atol": 1e-12}})
    d = run(scene, tmp_path, method)
    assert np.max(np.abs(d["mu"] - sol.sol(d["t"])[0])) < 1e-4


def test_a_ramp_late_in_time_costs_what_it_costs_early(tmp_path):
    """∂f/∂t of a ramp by a forward difference must use the increment t + δ really has:
    at t ≈ 1e4 s the same 10 ms ramp takes as many steps as at t = 0 (within 20 %)."""
    from stzfield.integrators.base import integrate
    from stzfield.integrators.rodas4 import Rodas4
    from stzfield.runner import build_model, initial_vector

    steps = []
    for t0 in (0.0, 1e4):
        scene = scene_with(schedule="ramp", points=[[0.01, 0.5]])
        m = build_model(scene)
        m.set_loading(t0, 0.1, 40.0)  # v = 0.1 + 40 (t - t0): the ramp, shifted to t0
        integ = integrate(Rodas4(m, t0, initial_vector(scene, m), t0 + 0.01, rtol=1e-8,
                                 atol=1e-11))
        steps.append(integ.stats["steps"])
    assert steps[1] <= 1.2 * steps[0], steps


def test_a_segment_ends_exactly_at_its_switching_time(tmp_path):
    """From the steady state at 0.1 m/s the steps grow until the last one is cut to reach
    the hold at 0.2 ms; t + (t_bound - t) misses t_bound by an ulp there, which used to leave
    a last step of 2.7e-20 s and a next segment that started with it (step size collapsed)."""
    from stzfield.lab import _start

    sc = stzfield.load_scene("lab_velocity_step")
    over = [*_start(sc, 0.1), ("loading.schedule", "steps"),
            ("loading.points", [[2e-4, 0.0], [1.02e-2, 0.1]]), ("loading.duration", 1.04e-2)]
    d = stzfield.read_output(stzfield.run(sc, tmp_path / "x.h5", overrides=over, progress=False))
    assert d["attrs"]["status"] == "complete"
    assert 2e-4 in d["t"] and np.min(np.diff(d["t"])) > 1e-12
