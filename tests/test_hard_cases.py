"""Hard cases (docs/model.md, "What makes it hard"): each runs to the end with finite values, χ > 0 and the slip
identity, or stops early with a clear physical message. ``-m slow`` adds the long ones."""

import numpy as np
import pytest

import stzfield
from stzfield.laws import I_TAU
from stzfield.output import read_output
from stzfield.runner import build_model
from stzfield.errors import SolverError


def check(tmp_path, sections, name="hard", slip_tol=1e-5):
    scene = stzfield.make_scene(sections, name=name)
    d = read_output(stzfield.run(scene, tmp_path / f"{name}.h5", progress=False))
    assert d["attrs"]["status"] == "complete"
    assert d["t"][-1] == pytest.approx(scene["loading.duration"])
    for k in ("mu", "chi", "gamma_pl", "slip", "slip_rate"):
        assert np.all(np.isfinite(d[k])), k
    assert np.all(d["chi"] > 0)
    v, h, p, G = (scene[k] for k in ("loading.v", "loading.h", "loading.p", "material.G"))
    expected = v * d["t"] - h * p / G * (d["mu"] - d["mu"][0])
    assert np.max(np.abs(d["slip"] - expected)) <= slip_tol * abs(v) * d["t"][-1]
    return d, scene


FAST = {
    "attenuation_far_below_cell": dict(
        grid={"n": 16}, loading={"duration": 0.01},
        effects={"vibration": {"enabled": True, "rho": 1e-2, "profile": "bottom",
                               "length": 1e-3 / 16 / 100},
                 "diffusion": {"enabled": True, "length": 3e-5}}),
    "step_in_chi": dict(
        grid={"n": 64}, loading={"duration": 0.01},
        initial={"profile": "step", "amplitude": 0.1, "center": 3e-4},
        effects={"diffusion": {"enabled": True, "length": 3e-5}}),
    "random_chi_no_diffusion": dict(
        grid={"n": 32}, loading={"duration": 0.01},
        initial={"profile": "noise", "amplitude": 0.01, "correlation_length": 5e-5, "seed": 3}),
    "strong_vibration_attenuated": dict(
        grid={"n": 32}, loading={"duration": 0.008},
        effects={"vibration": {"enabled": True, "rho": 1e-2, "profile": "both", "length": 5e-5}}),
    "unloading_from_slip": dict(
        loading={"v": -0.2, "duration": 0.01}, initial={"mu": 1.0, "chi": 0.25}),
}


@pytest.mark.parametrize("case", FAST)
def test_hard_case(tmp_path, case):
    check(tmp_path, FAST[case])


def test_random_chi_without_diffusion_keeps_cells_independent(tmp_path):
    """D = 0: each cell is the paper's ODE, all sharing one μ; no coupling in z."""
    d, scene = check(tmp_path, FAST["random_chi_no_diffusion"])
    # the band forms in the initially loosest cell
    j = int(np.argmax(d["slip_rate"]))
    assert np.argmax(np.abs(d["gamma_pl"][j])) == np.argmax(d["chi"][0])


def test_excursion_beyond_q0_inside_a_band(tmp_path):
    """Inside a hot band q = τ|γ̇pl| passes q0 = 2 (no χ̂ exists there) and χ runs far above
    1, while the rest of the layer stays jammed with zero plastic rate."""
    scene_dict = dict(loading={"h": 0.01, "v": 1.0, "duration": 0.0046}, grid={"n": 128},
                      initial={"profile": "gaussian", "amplitude": 0.002, "center": 0.005,
                               "width": 5e-4},
                      effects={"diffusion": {"enabled": True, "length": 3.5e-4}})
    d, scene = check(tmp_path, scene_dict)
    tau = build_model(scene).P[I_TAU]
    assert tau * np.abs(d["gamma_pl"]).max() >= 2.0
    assert d["chi"].max() > 1.0
    j = int(np.argmax(d["slip_rate"]))
    assert np.count_nonzero(d["gamma_pl"][j] == 0.0) > 64


def test_failure_is_reported_with_time_and_place(tmp_path, monkeypatch):
    """A collapsing step size stops the run with a message naming t, the cell and z."""
    from stzfield.integrators import rodas4

    monkeypatch.setattr(rodas4.Rodas4, "_attempt", lambda self, h, *args: None)
    with pytest.raises(SolverError, match=r"t = .* s.*cell \d+ \(z = .* m\).*resume"):
        stzfield.run(stzfield.make_scene({"grid": {"n": 4}}), tmp_path / "f.h5", progress=False)
    d = read_output(tmp_path / "f.h5")
    assert d["attrs"]["status"] == "failed"


@pytest.mark.slow
def test_slow_loading_over_a_long_duration(tmp_path):
    d, _ = check(tmp_path, dict(loading={"v": 1e-6, "duration": 600.0}))
    assert d["mu"].max() > 1.0  # it loaded far enough to yield


@pytest.mark.slow
def test_2048_cells(tmp_path):
    check(tmp_path, dict(loading={"h": 0.01, "v": 1.0, "duration": 0.006}, grid={"n": 2048},
                         initial={"profile": "gaussian", "amplitude": 0.002, "center": 0.005,
                                  "width": 5e-4},
                         effects={"diffusion": {"enabled": True, "length": 3.5e-4}},
                         output={"dt": 1e-4, "dmu": 0.05, "dlog_rate": 0.5}))


@pytest.mark.slow
def test_thousand_stick_slip_cycles(tmp_path):
    d, _ = check(tmp_path, dict(loading={"duration": 3.0}, solver={"rtol": 1e-6},
                                output={"dt": 1e-4, "dmu": 0.05, "dlog_rate": 1.0}),
                 slip_tol=1e-4)
    from stzfield.diagnostics import slip_events

    assert slip_events(d)["n_events"] >= 1000
