"""Lab protocols (stzfield.lab) against independent references: the steady-state solver
at both rates of a velocity step, the shear stress across a normal-stress step, and the
hold physics of the homogeneous model (no plastic flow at v = 0 without vibration)."""

import math
import subprocess
import sys

import numpy as np
import pytest

import stzfield
from stzfield.lab import slide_hold_slide, steady_curve, velocity_step
from stzfield.scene import SceneError
from stzfield.steady import steady_states
from stzfield.runner import build_model

SCENE = "lab_velocity_step"


def test_a_velocity_step_ends_at_the_steady_state_of_the_new_rate(tmp_path):
    sc = stzfield.load_scene(SCENE)
    res = velocity_step(sc, 1.0, tmp_path / "vs.h5", t_step=0.02, duration=0.05)
    m = build_model(sc)
    (chi0, mu0), = steady_states(m, 0.1)
    (chi1, mu1), = steady_states(m, 1.0)
    assert res["mu_ss0"] == pytest.approx(mu0, abs=1e-9)  # started at the steady state
    assert res["mu_ss1"] == pytest.approx(mu1, abs=1e-6) and res["settled"]
    assert res["a_minus_b"] == pytest.approx((mu1 - mu0) / math.log(10), abs=1e-6)
    # the direct effect: μ rises above μ_ss0 before it falls; d_c a positive slip
    assert res["mu_peak"] > mu0 and res["direct_effect"] > 0
    assert 0 < res["evolution_distance"] < res["data"]["slip"][-1]
    # the steady curve gives the same a - b sign (velocity weakening between the rates)
    curve = steady_curve(sc, np.geomspace(0.1, 1.0, 9))
    assert np.all(curve["a_minus_b"] < 0)
    assert curve["mu"][0] == pytest.approx(mu0, rel=1e-12)


def test_a_velocity_step_on_a_layer_is_the_homogeneous_step(tmp_path):
    """A uniform layer (no seed) steps exactly like one cell: its start is uniform too."""
    sc = stzfield.load_scene(SCENE)
    one = velocity_step(sc, 1.0, tmp_path / "one.h5", t_step=0.01, duration=0.03)
    (chi0, mu0), = steady_states(build_model(sc), 0.1)
    layer = sc.derive(["grid.n=8", "effects.diffusion.enabled=true", f"initial.chi={chi0!r}",
                       f"initial.mu={mu0!r}"])
    lay = velocity_step(layer, 1.0, tmp_path / "layer.h5", t_step=0.01, duration=0.03)
    for key in ("mu_peak", "mu_ss1", "direct_effect", "a_minus_b"):
        assert lay[key] == pytest.approx(one[key], rel=1e-6), key


def test_holds_relax_without_healing_in_the_homogeneous_model(tmp_path):
    """At v = 0 and ρ = 0, μ̇ = -(k h/p) ⟨γ̇pl⟩ relaxes the stress, and χ̇ ∝ γ̇pl: once the
    stress is below the yield stress nothing moves, so every hold ends at the same state and
    re-shear returns to the steady friction without a peak above it (no healing)."""
    sc = stzfield.load_scene(SCENE)
    res = slide_hold_slide(sc, [1e-3, 1e-2], tmp_path / "shs.h5", reshear=0.005)
    r1, r2 = res["rows"]
    assert r1["relaxation"] > 1e-3
    assert r2["relaxation"] == pytest.approx(r1["relaxation"], rel=1e-6)
    assert abs(r1["delta_mu_peak"]) < 1e-8 and abs(r2["delta_mu_peak"]) < 1e-8


def test_lab_command_writes_table_and_plot_and_refuses_bad_input(tmp_path, capsys):
    from stzfield.cli import main

    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "stzfield", "lab", "steady", SCENE, "--v",
                        "0.01:1:5", "-o", str(out)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (out / "steady.png").stat().st_size > 0
    assert len([ln for ln in (out / "steady.md").read_text().splitlines() if ln[:3] in ("| 0", "| 1")]) == 5
    bad = tmp_path / "bad"
    for args, option in ((["step", SCENE, "--at", "1"], "--at"),
                         (["step", SCENE, "--at", "1e-12"], "--at"),
                         (["step", SCENE, "--to", "0.1"], "--to"),
                         (["step", SCENE, "--to", "1e9"], "--to"),
                         (["shs", SCENE, "--holds", "0"], "--holds"),
                         (["shs", SCENE, "--holds", "1e-20"], "--holds"),
                         (["shs", SCENE, "--holds", "1e9"], "--holds"),
                         (["shs", SCENE, "--reshear", "1e9"], "--reshear"),
                         (["step", SCENE, "--to", "-1"], "")):
        capsys.readouterr()  # in-process: a process each cost 15 s; main prints what exits
        assert main(["lab", *args, "-o", str(bad)]) == 2, args
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert option in err and "loading.points" not in err, err
        assert not bad.exists()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "velocity_step.h5").write_text("precious")
    for extra in ([], ["--force"]):
        assert main(["lab", "step", SCENE, "-o", str(foreign), *extra]) == 2
        err = capsys.readouterr().err
        assert "use another folder (-o)" in err, err
    assert (foreign / "velocity_step.h5").read_text() == "precious"
    with pytest.raises(SceneError, match="hold_v"):
        slide_hold_slide(stzfield.load_scene(SCENE), [1e-3], tmp_path / "x.h5", hold_v=0.2)
    assert not (tmp_path / "x.h5").exists()


def test_lab_scenes_do_what_they_say(tmp_path):
    """The shipped protocol scenes: the normal-stress step keeps μp continuous and ends at
    the steady friction at the new p; the hold series holds (slip stops)."""
    d = stzfield.read_output(stzfield.run("lab_normal_stress_step", tmp_path / "p.h5",
                                          progress=False))
    sc = stzfield.load_scene("lab_normal_stress_step")
    from stzfield.stability import Analysis

    (b,) = Analysis(sc).branches(p=50e6)
    assert d["p"][-1] == 50e6 and d["mu"][-1] == pytest.approx(b.mu, abs=1e-7)
    d = stzfield.read_output(stzfield.run("lab_slide_hold_slide", tmp_path / "shs.h5",
                                          progress=False))
    t, slip = d["t"], d["slip"]
    late_hold = (t > 0.05) & (t < 0.141)  # within the 100 ms hold, after the relaxation
    assert np.ptp(slip[late_hold]) < 1e-12
    assert slip[-1] - slip[t <= 0.141][-1] > 0.5e-3  # re-shear: 10 ms at 0.1 m/s


def test_existing_results_are_not_replaced_without_force(tmp_path):
    out = tmp_path / "lab"
    cmd = [sys.executable, "-m", "stzfield", "lab", "steady", SCENE, "--v", "0.1,1", "-o", str(out)]
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    before = (out / "steady.md").read_bytes()
    p = subprocess.run([*cmd[:7], "0.2,2", *cmd[8:]], capture_output=True, text=True)
    assert p.returncode == 2 and "--force" in p.stderr
    assert (out / "steady.md").read_bytes() == before
    assert subprocess.run([*cmd, "--force"], capture_output=True).returncode == 0
    afile = tmp_path / "afile"
    afile.write_text("precious")
    for sub in (["lab", "steady", SCENE], ["stability", "paper_fig4_unvibrated"]):
        p = subprocess.run([sys.executable, "-m", "stzfield", *sub, "-o", str(afile)],
                           capture_output=True, text=True)
        assert p.returncode == 2 and "existing file" in p.stderr
    assert afile.read_text() == "precious"


def test_a_step_down_measures_the_drop_and_other_loading_is_held(tmp_path):
    """A step down: the direct effect is a drop (a > 0 from a negative Δμ over a negative
    ln(v1/v0)); the normal-stress schedule of the scene is held off during the protocol."""
    sc = stzfield.load_scene(SCENE, ["loading.v=1.0"])
    res = velocity_step(sc, 0.3, tmp_path / "down.h5", t_step=0.01, duration=0.04)
    assert res["mu_peak"] < res["mu_ss0"] and res["direct_effect"] > 0
    (chi1, mu1), = steady_states(build_model(sc), 0.3)
    assert res["mu_ss1"] == pytest.approx(mu1, abs=1e-6)
    held = velocity_step(stzfield.load_scene("lab_normal_stress_step"), 1.0,
                         tmp_path / "held.h5", t_step=0.01, duration=0.03)
    assert np.all(held["data"]["p"] == 40e6)


def test_an_interrupted_protocol_resumes_and_a_finished_one_is_reused(tmp_path, monkeypatch):
    """SIGTERM in the middle of a velocity step: run again, the protocol resumes its own
    file and ends bit for bit where an uninterrupted one does; a third call reads the
    complete file instead of recomputing it; another run's file there is not replaced
    without overwrite."""
    from interrupts import sigterm_during

    sc = stzfield.load_scene(SCENE)
    kw = dict(t_step=0.01, duration=0.03)
    ref = velocity_step(sc, 1.0, tmp_path / "ref.h5", **kw)
    cut = tmp_path / "cut.h5"
    sigterm_during(monkeypatch, lambda: velocity_step(sc, 1.0, cut, **kw),
                   lambda k, integ: integ.t > 0.015)
    assert stzfield.file_info(cut)["status"] == "interrupted"
    got = velocity_step(sc, 1.0, cut, **kw)
    for key in ("t", "mu", "chi", "slip"):
        np.testing.assert_array_equal(got["data"][key], ref["data"][key])
    assert got["a_minus_b"] == ref["a_minus_b"]
    stamp = cut.stat().st_mtime_ns
    assert velocity_step(sc, 1.0, cut, **kw)["mu_peak"] == ref["mu_peak"]
    assert cut.stat().st_mtime_ns == stamp
    with pytest.raises(stzfield.OutputError, match="force"):
        velocity_step(sc, 2.0, cut, **kw)
    assert cut.stat().st_mtime_ns == stamp


def test_a_reshear_too_short_to_reload_has_no_peak(tmp_path):
    """0.5 µs of re-shear at 0.1 m/s on k = 1.09e12 Pa/m reloads at most (k v/p) · 0.5 µs
    = 1.4e-3 of μ, less than the relaxation of a 10 ms hold: μ never gets back to μ before,
    so there is no Δμ peak (reported as nan and flagged), not a negative one. (The same
    hold found a step of one ulp at the end of the first segment, which collapsed the
    next segment's first step: fixed.)"""
    sc = stzfield.load_scene(SCENE)
    res = slide_hold_slide(sc, [1e-2], tmp_path / "short.h5", reshear=5e-7)
    (row,) = res["rows"]
    assert row["relaxation"] > 2e-3
    assert not row["reshear_long_enough"] and math.isnan(row["delta_mu_peak"])
    (ok,) = slide_hold_slide(sc, [1e-2], tmp_path / "long.h5", reshear=5e-3)["rows"]
    assert ok["reshear_long_enough"] and abs(ok["delta_mu_peak"]) < 1e-8
