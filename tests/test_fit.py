"""Fitting scene keys to records (stzfield.fit, stzfield.records): truth recovered from
noise-free and noisy synthetic records, an exact symmetry of the model reported as a
combination the record cannot constrain, the fitted scene reproducing the fit, bad records
refused, parallel runs equal to serial ones, and an interrupted fit resumed from its cache."""

import math
import subprocess
import sys

import numpy as np
import pytest

import stzfield
from stzfield.fit import Evaluator, fit, make_problem, write_fit
from stzfield.records import RecordError, check_record, read_record, write_record
from stzfield.runner import simulate

SHIPPED = {  # record: its free keys (those of its 'true' metadata)
    "velocity_step": ["material.eps0", "material.chi_hat0", "material.eps1"],
    "stick_slip": ["material.eps0", "material.chi_hat0"],
    "vibrated": ["material.A0", "effects.vibration.rho"],
}


def true_values(rec):
    return {k.strip(): float(v) for k, v in
            (part.split("=") for part in rec.meta["true"].split(","))}


def synthetic(scene, overrides, n, sigma=None, duration=None):
    sc = scene.derive([("solver.rtol", 1e-11), ("solver.atol", 1e-14), *overrides])
    t = np.linspace(0, duration or sc["loading.duration"], n + 1)[1:]
    sim = simulate(sc, t)
    cols = {"t": (t, "s"), "mu": (sim["mu"], "-")}
    if sigma:
        cols["sigma_mu"] = (np.full(n, sigma), "-")
    return check_record(cols, path="synthetic")


def test_simulate_reads_a_run_as_stzfield_run_stores_it(tmp_path):
    """runner.simulate at the stored sample times of a run equals the stored samples bit
    for bit (the same integration), also on a layer; its wall limit ends a run early."""
    for name, over in (("lab_velocity_step", []), ("paper_fig4_vibrated", ["grid.n=8"])):
        sc = stzfield.load_scene(name, over)
        d = stzfield.read_output(stzfield.run(sc, tmp_path / f"{name}.h5", progress=False))
        sim = simulate(sc, d["t"])
        for key in ("mu", "slip", "slip_rate", "chi", "p"):
            np.testing.assert_array_equal(sim[key], d[key])
    with pytest.raises(TimeoutError, match="budget"):
        simulate(stzfield.load_scene("shear_band_seeded"), [0.012], wall_limit=0.01)
    for bad in ([0.001, math.nan, 0.002], [math.nan], [0.002, 0.001], [-1e-3], [1.0]):
        with pytest.raises(stzfield.SceneError, match="sorted 1-D array"):
            simulate(sc, bad)


def test_a_noise_free_record_is_recovered_to_the_solver_tolerance():
    """From the shipped scene's values (25 % and 7 % off), the least-squares fit lands on
    the values that made the record to 1e-6 (the runs are accurate to about rtol)."""
    sc = stzfield.load_scene("lab_velocity_step")
    truth = {"material.eps0": 1.2, "material.chi_hat0": 0.32}
    rec = synthetic(sc, truth.items(), 200)
    res = fit(sc, rec, list(truth), rtol=1e-10, profile_points=0)
    for key, v in zip(res.problem.free, res.values):
        assert v == pytest.approx(truth[key], rel=1e-6), key
    assert math.sqrt(res.s2) < 1e-7  # the residual noise level: the solver's, not data's


def test_chi_hat0_is_bounded_by_a_fixed_chi_hat_a():
    """χ̂0 < χ̂A is a bound of whichever of the two is free, so no trial point is an invalid
    scene. Before, the velocity-step fit ran into χ̂0 ≥ χ̂A from its shipped start at some
    tolerances (25 failed runs, stuck at χ²/(m - n) = 6 instead of 1)."""
    rec = read_record("velocity_step")
    sc = stzfield.load_scene(rec.meta["scene"])
    p = make_problem(sc, rec, ["material.eps0", "material.chi_hat0"])
    assert p.hi[1] == pytest.approx(sc["material.chi_hatA"] * (1 - 1e-6))
    p = make_problem(sc, rec, ["material.chi_hatA"])
    assert p.lo[0] == pytest.approx(sc["material.chi_hat0"] * (1 + 1e-6))
    res = fit(sc, rec, SHIPPED["velocity_step"], profile_points=0, rtol=9e-10)
    assert res.failed == 0
    assert 0.85 < res.chi2_red < 1.15


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_record_is_recovered_within_two_sigma(name):
    """The shipped noisy records (σ = 1e-3 on μ): fitted from their shipped scene's values,
    every key lands within 2σ of the truth, is reported constrained, and χ²/(m - n) is
    about 1 (the misfit is the noise)."""
    rec = read_record(name)
    sc = stzfield.load_scene(rec.meta["scene"])
    res = fit(sc, rec, SHIPPED[name], profile_points=0)
    truth = true_values(rec)
    p = res.problem
    for j, key in enumerate(p.free):
        x_true = math.log(truth[key]) if p.log[j] else truth[key]
        assert abs(res.x[j] - x_true) < 2 * res.sigma_x[j], (key, res.values[j], truth[key])
        assert res.constrained[j], res.reasons[j]
    assert 0.85 < res.chi2_red < 1.15


def test_an_event_table_is_fitted_within_two_sigma():
    """The shipped event table (peak times, peak μ and stress drops of the stick_slip
    record's true run, noise σ_t = 20 µs, σ = 2e-3): the model's peaks are its exact extrema
    on the continuous extension, so the misfit is smooth in the parameters. χ²/(m - n) is 2.5
    here: this noise draw is already 2.3 per residual at the true values."""
    rec = read_record("stick_slip_events")
    assert rec.events["t"].size == 4 and rec.t is None
    res = fit(stzfield.load_scene(rec.meta["scene"]), rec, SHIPPED["stick_slip"],
              profile_points=0)
    truth = true_values(rec)
    for j, key in enumerate(res.problem.free):
        assert abs(res.x[j] - math.log(truth[key])) < 2 * res.sigma_x[j], key
        assert res.constrained[j]
    with pytest.raises(RecordError, match="only misfit is --misfit events"):
        make_problem(stzfield.load_scene(rec.meta["scene"]), rec, ["material.eps0"],
                     terms="mu,events")


def test_a_jump_inside_the_difference_step_does_not_enter_the_jacobian_as_a_slope():
    """r(x) = (2x, 3x + 0.1 H(x - x0), -x + 0.1 H(x0 - x), x²) with x0 inside the step: the
    central difference gives the jumps 0.1/2h = 5e4 as slopes; the difference the fit
    uses gives each residual's slope on the side without the jump, and keeps the central
    difference of the smooth residuals exactly."""
    from stzfield.fit import _difference

    def r(x):
        return np.array([2.0 * x, 3.0 * x + 0.1 * (x > 0.5), -x + 0.1 * (x < 0.5), x * x])
    for x in (0.5 - 3e-7, 0.5 + 9e-7):
        h = 1e-6
        d = _difference(r(x), r(x + h), r(x - h), x, x + h, x - h)
        np.testing.assert_allclose(d[:3], [2.0, 3.0, -1.0], rtol=1e-9)
        assert d[3] == (r(x + h)[3] - r(x - h)[3]) / ((x + h) - (x - h))


def test_an_exact_symmetry_of_the_model_is_reported_unconstrained():
    """Without frictional noise and vibration the model depends on ε0, R0 and εZ only
    through ε0R0 (in γ̇pl) and ε0/εZ (in T): scaling ε0 and εZ by c and R0 by 1/c changes
    nothing. The fit must say so: all three keys unconstrained, and the weak combination
    ln ε0 - ln R0 + ln εZ (up to sign and scale)."""
    sc = stzfield.load_scene("paper_fig4_unvibrated", ["effects.friction_noise.enabled=false"])
    rec = synthetic(sc, [], 300, sigma=1e-3, duration=0.01)
    sc = sc.derive([("loading.duration", 0.01)])
    free = ["material.eps0", "material.R0", "material.epsZ"]
    res = fit(sc, rec, free, profile_points=0)
    assert not any(res.constrained)
    (weak,) = res.weak
    d = weak["direction"] / weak["direction"][0]
    np.testing.assert_allclose(d, [1.0, -1.0, 1.0], atol=1e-3)
    assert "ln material.eps0" in weak["text"] and "- 1.00 ln material.R0" in weak["text"]
    # and with the symmetry broken by fixing R0, the other two are constrained
    two = fit(sc, rec, ["material.eps0", "material.epsZ"], profile_points=0)
    assert all(two.constrained) and not two.weak


def test_the_fitted_scene_reproduces_the_fit_and_the_report_is_written(tmp_path):
    rec = read_record("vibrated")
    sc = stzfield.load_scene("paper_fig4_vibrated")
    res = fit(sc, rec, SHIPPED["vibrated"], profile_points=3)
    paths = write_fit(res, tmp_path / "fit")
    assert [p.name for p in paths] == ["fit.md", "fit.json", "fit.png", "fitted.toml"]
    again = stzfield.load_scene(paths[3])
    np.testing.assert_array_equal(simulate(again, rec.t)["mu"], res.model_mu)
    for key, v in zip(res.problem.free, res.values):
        assert again[key] == v
    assert "| `material.A0` [-] |" in paths[0].read_text()
    prof = res.profiles["material.A0"]
    assert prof["delta_chi2"].min() == pytest.approx(0.0, abs=1e-6)
    assert prof["delta_chi2"].max() > 1.0  # scanned out to 3σ: Δχ² ≈ 9 for a parabola
    with pytest.raises(stzfield.OutputError, match="force"):
        write_fit(res, tmp_path / "fit")


def _csv(tmp_path, text):
    p = tmp_path / "r.csv"
    p.write_text(text)
    return p


GOOD = "t [s],mu [-]\n" + "".join(f"{0.001 * i!r},{0.5 + 0.01 * i!r}\n" for i in range(1, 13))


@pytest.mark.parametrize("text,words", [
    (GOOD.replace("0.003,", "0.0005,", 1), ["not sorted", "t[2]"]),
    (GOOD.replace("0.003,", "0.002,", 1), ["duplicate time t = 0.002"]),
    (GOOD.replace("0.53\n", "nan\n", 1), ["column 'mu'", "nan"]),
    (GOOD.replace("t [s]", "t [ms]"), ["column 't' is in [ms], expected [s]"]),
    (GOOD.replace("mu [-]", "mu [Pa]"), ["column 'mu' is in [Pa]", "normal stress"]),
    ("t [s],mu [-]\n0.001,0.5\n0.002,0.6\n", ["2 samples", "at least 10"]),
    (GOOD.replace(",0.5", ",5e7", 1), ["mu is the stress ratio"]),
    (GOOD.replace("t [s]", "t"), ["no unit in brackets"]),
    (GOOD.replace("mu [-]", "friction [-]"), ["unknown column 'friction'"]),
    (GOOD.replace("0.001,0.51", "0.001,abc", 1), ["'abc' is not a number"]),
    ("", ["no header row"]),
    ("# sigma_mu: 0.002\nt_peak [s],mu_peak [-],stress_drop [-]\n0.004,1.2,0.9\n",
     ["needs sigma_t [s]"]),
    ("# sigma_mu: 0.002\n# sigma_t: 1e-5\nt_peak [s],mu_peak [-],stress_drop [-]\n"
     "0.004,1.2,0.9\n0.003,1.1,0.5\n", ["t_peak must increase"]),
    ("# sigma_mu: 0.002\n# sigma_t: 1e-5\nt_peak [s],mu_peak [-],stress_drop [-]\n"
     "0.004,1.2,-0.9\n", ["stress_drop of event 0"]),
    ("t_peak [s],mu [-]\n0.004,1.2\n", ["unknown column 'mu'"]),
    # σ twice, disagreeing (before, the column won without a word)
    ("# sigma_mu: 1e-3\nt [s],mu [-],sigma_mu [-]\n"
     + "".join(f"{0.001 * i!r},0.5,0.002\n" for i in range(1, 13)),
     ["sigma_mu is given twice", "'# sigma_mu: 1e-3'", "keep one"]),
    ("# sigma_mu: 0.002\n# sigma_t: 1e-5\nt_peak [s],mu_peak [-],stress_drop [-],sigma_t [s]\n"
     "0.004,1.2,0.9,2e-5\n", ["sigma_t is given twice"]),
])
def test_bad_records_are_refused_with_the_problem_named(tmp_path, text, words):
    with pytest.raises(RecordError) as err:
        read_record(_csv(tmp_path, text))
    for w in words:
        assert w in str(err.value)


def test_bad_fit_input_is_refused_before_any_run(tmp_path):
    sc = stzfield.load_scene("lab_velocity_step")
    rec = read_record("velocity_step")
    for free, bounds, words in (
            (["material.nope"], None, "unknown scene key"),
            (["grid.n"], None, "only such keys can be fitted"),
            (["material.A0"], None, "does not use this key"),
            (["material.eps0", "material.eps0"], None, "listed twice"),
            (["material.eps0"], {"material.eps0": (2.0, 1.0)}, "need lo < hi"),
            (["material.eps0"], {"material.eps0": (2.0, 3.0)}, "outside its bounds")):
        with pytest.raises(stzfield.SceneError, match=words):
            make_problem(sc, rec, free, bounds)
    short = stzfield.load_scene("lab_velocity_step", ["loading.duration=0.04"])
    with pytest.raises(RecordError, match="after the scene's loading.duration"):
        make_problem(short, rec, ["material.eps0"])
    # the command: one line, exit 2, nothing written
    out = tmp_path / "out"
    afile = tmp_path / "afile"
    afile.write_text("keep")
    for args in (["velocity_step", "--free", "material.nope"],
                 ["velocity_step", "--free", "solver.rtol"],
                 ["velocity_step", "--free", "loading.duration"],
                 ["velocity_step", "--free", "material.eps0", "--starts", "0"],
                 ["velocity_step", "--free", "material.eps0", "--spread", "1"],
                 ["velocity_step", "--free", "material.eps0", "--rtol", "1e-4"],
                 ["velocity_step", "--free", "material.eps0", "--misfit", "mu=1,mu=5"],
                 [str(_csv(tmp_path, GOOD.replace("mu [-]", "mu [-],mu [-]").replace(
                     "\n0.0", ",0.5\n0.0").replace("0.62\n", "0.62,0.5\n"))),
                  "--scene", "lab_velocity_step", "--free", "material.eps0"],
                 [str(_csv(tmp_path, GOOD.replace("t [s]", "t [ms]"))), "--scene",
                  "lab_velocity_step", "--free", "material.eps0"],
                 ["velocity_step", "--free", "material.eps0", "--bounds", "material.eps0=a:b"],
                 ["no_such_record", "--free", "material.eps0"]):
        p = subprocess.run([sys.executable, "-m", "stzfield", "fit", *args, "-o", str(out)],
                           capture_output=True, text=True)
        assert p.returncode == 2, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
        assert not out.exists()
    p = subprocess.run([sys.executable, "-m", "stzfield", "fit", "velocity_step", "--free",
                        "material.eps0", "-o", str(afile / "sub")], capture_output=True, text=True)
    assert p.returncode == 2 and "is a file, not a folder" in p.stderr
    assert afile.read_text() == "keep"


def test_a_byte_order_mark_is_read_and_a_repeated_column_is_refused(tmp_path):
    p = tmp_path / "bom.csv"
    p.write_text("\ufeff# scene: lab_velocity_step\n" + GOOD, encoding="utf-8")
    rec = read_record(p)
    assert rec.meta["scene"] == "lab_velocity_step" and rec.t.size == 12
    with pytest.raises(RecordError, match="column 'mu' appears twice"):
        read_record(_csv(tmp_path, "t [s],mu [-],mu [-]\n" + "".join(
            f"{0.001 * i!r},0.5,0.5\n" for i in range(1, 13))))


def test_a_weight_on_every_term_changes_neither_the_fit_nor_its_uncertainty():
    """Weights balance terms; with σ given, weighting the only term by 3 must leave the
    values, χ²/(m - n), σ and the verdicts as they are (the covariance is that of the
    weighted estimator, and χ² is taken without the weights)."""
    rec = read_record("vibrated")
    sc = stzfield.load_scene("paper_fig4_vibrated")
    one = fit(sc, rec, SHIPPED["vibrated"], terms="mu", profile_points=2)
    three = fit(sc, rec, SHIPPED["vibrated"], terms="mu=3", profile_points=2)
    np.testing.assert_allclose(three.x, one.x, rtol=0, atol=1e-8)
    np.testing.assert_allclose(three.sigma_x, one.sigma_x, rtol=1e-4)
    assert three.chi2_red == pytest.approx(one.chi2_red, rel=1e-6)
    assert three.constrained == one.constrained
    for key in one.profiles:
        np.testing.assert_allclose(three.profiles[key]["delta_chi2"],
                                   one.profiles[key]["delta_chi2"], rtol=1e-3, atol=1e-3)
    with pytest.raises(RecordError, match="only misfit is --misfit events"):
        make_problem(sc, read_record("stick_slip_events"), ["material.A0"], terms="mu")


def test_a_model_that_does_not_fit_within_sigma_is_not_called_constrained(tmp_path):
    """The velocity-step record was made with ε1 = 0.25; the scene has 0.3. Fitting ε0 and
    χ̂0 alone cannot explain it: χ²/(m - n) ≈ 16 with the record's σ, so no key is reported
    constrained and the report says the model does not fit (the 1σ ranges would be 20σ off
    the truth)."""
    rec = read_record("velocity_step")
    res = fit(stzfield.load_scene("lab_velocity_step"), rec,
              ["material.eps0", "material.chi_hat0"], profile_points=0)
    assert res.chi2_red > 10
    assert not any(res.constrained)
    assert all("does not fit the record" in r for r in res.reasons)
    paths = write_fit(res, tmp_path / "f")
    assert "the model does not fit the record" in paths[0].read_text()
    import json

    def no_constants(name):
        raise AssertionError(f"non-standard JSON {name}")

    json.loads(paths[1].read_text(), parse_constant=no_constants)


def test_a_sigma_ten_times_the_scatter_is_reported_and_the_slip_rate_sigma_is_not_given():
    """The vibrated record with its σ stated 10 times too large: χ²/(m - n) ≈ 0.01, 4
    standard deviations below 1 many times over: the report says at its top that σ is
    larger than the scatter and the 1σ ranges too wide (before, nothing was said); the
    verdicts stand, as for a noise-free record with a stated σ (the symmetry test below).
    A slip-rate misfit takes s² from its residuals even where the record gives sigma_mu
    (σ_v is assumed)."""
    from stzfield.fit import report_text

    rec = read_record("vibrated")
    loose = check_record({"t": (rec.t, "s"), "mu": (rec.mu, "-"),
                          "sigma_mu": (10 * rec.sigma_mu, "-")}, path="loose")
    res = fit(stzfield.load_scene("paper_fig4_vibrated"), loose, SHIPPED["vibrated"],
              profile_points=0)
    assert res.chi2_red < 0.02 and res.s2 == 1.0
    assert all(res.constrained)
    assert "far below 1: the record scatters less than its σ" in report_text(res)
    rates = fit(stzfield.load_scene("paper_fig4_vibrated"), rec, ["material.A0"],
                terms="slip_rate", profile_points=0)
    assert rates.s2 == pytest.approx(rates.chi2_red) and rates.s2 != 1.0


def test_which_records_give_their_sigma():
    """σ is the record's for μ(t) with sigma_mu and for an event table; not for the events
    of a sampled μ(t) (σ_t is the sample interval) nor the slip rate (σ_v is assumed). A
    float32 σ column equal to the metadata's is one σ, not two."""
    from stzfield.fit import sigma_given

    sc = stzfield.load_scene("paper_fig4_unvibrated")
    stick = read_record("stick_slip")
    assert sigma_given(make_problem(sc, stick, ["material.eps0"]))
    assert not sigma_given(make_problem(sc, stick, ["material.eps0"], terms="mu,events"))
    assert sigma_given(make_problem(sc, read_record("stick_slip_events"), ["material.eps0"]))
    rec = read_record("vibrated")
    assert not sigma_given(make_problem(stzfield.load_scene("paper_fig4_vibrated"), rec,
                                        ["material.A0"], terms="mu,slip_rate"))
    same = check_record({"t": (rec.t, "s"), "mu": (rec.mu, "-"),
                         "sigma_mu": (rec.sigma_mu.astype(np.float32), "-")},
                        meta={"sigma_mu": "0.001"})
    assert same.sigma_mu[0] == np.float32(0.001)


def test_the_command_exits_143_on_sigterm_resumes_and_takes_the_folder_alone(tmp_path):
    """SIGTERM in the middle: exit 143 and the message; a second fit into the same folder
    while the first runs is refused; the same command again replays the kept runs and ends
    with the report of the uninterrupted fit."""
    import os
    import signal
    import time

    out = tmp_path / "f"
    cmd = [sys.executable, "-m", "stzfield", "fit", "velocity_step", "--free",
           "material.eps0,material.chi_hat0,material.eps1", "--workers", "1",
           "--profile-points", "4", "-o", str(out)]  # the profiles: time to interrupt it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cache = out / "fit_runs.npz"
    for _ in range(600):
        if cache.exists():
            break
        time.sleep(0.05)
    other = subprocess.run(cmd, capture_output=True, text=True)
    assert other.returncode == 2 and "another stzfield process" in other.stderr
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "fit interrupted" in err and "fit_runs.npz" in err
    assert not (out / "fit.md").exists()
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    text = (out / "fit.md").read_text()
    assert "replayed from the cache" in text
    ref = fit(stzfield.load_scene("lab_velocity_step"), read_record("velocity_step"),
              ["material.eps0", "material.chi_hat0", "material.eps1"], profile_points=0)
    import json

    got = json.loads((out / "fit.json").read_text())
    assert [r["value"] for r in got["free"]] == [float(v) for v in ref.values]


def test_records_round_trip_and_a_stzfield_output_is_a_record(tmp_path):
    rec = read_record("stick_slip")
    back = read_record(write_record(tmp_path / "copy.csv", rec.t, rec.mu, rec.slip_rate,
                                    meta=rec.meta))
    np.testing.assert_array_equal(back.t, rec.t)
    np.testing.assert_array_equal(back.mu, rec.mu)
    assert back.meta["true"] == rec.meta["true"]
    h5 = stzfield.run("paper_fig4_unvibrated", tmp_path / "run.h5", progress=False)
    d = stzfield.read_output(h5)
    from_h5 = read_record(h5)
    assert "scene" not in from_h5.meta and "[loading]" in from_h5.meta["scene_toml"]
    np.testing.assert_array_equal(from_h5.mu, d["mu"])
    np.testing.assert_array_equal(from_h5.slip_rate, d["slip_rate"])


def test_parallel_runs_equal_serial_runs():
    rec = read_record("vibrated")
    p = make_problem(stzfield.load_scene("paper_fig4_vibrated"), rec, SHIPPED["vibrated"])
    xs = [p.start + d for d in (0.0, 0.01, -0.02)]
    serial = Evaluator(p)([x.copy() for x in xs])
    par = Evaluator(p, workers=2)
    try:
        parallel = par([x.copy() for x in xs])
    finally:
        par.close()
    for a, b in zip(serial, parallel):
        np.testing.assert_array_equal(a[0], b[0])


def test_starts_on_dask_workers_give_the_serial_result():
    """With workers, each start is one task (its runs serial on a worker): the starts, their
    results and the best fit are those of the serial fit."""
    rec = read_record("vibrated")
    sc = stzfield.load_scene("paper_fig4_vibrated")
    serial = fit(sc, rec, SHIPPED["vibrated"], starts=3, profile_points=0)
    par = fit(sc, rec, SHIPPED["vibrated"], starts=3, profile_points=0, workers=2)
    np.testing.assert_array_equal(par.x, serial.x)
    for a, b in zip(serial.starts, par.starts):
        np.testing.assert_array_equal(a["start"], b["start"])
        assert a["cost"] == b["cost"]
    assert par.runs == serial.runs


def test_an_interrupted_fit_resumes_from_its_cache(tmp_path, monkeypatch):
    """Ctrl-C after 15 runs: the runs so far are in the cache; the same fit run again replays
    them, goes on, and ends exactly where an uninterrupted fit ends; a third time it runs
    nothing."""
    from stzfield import fit as fitmod

    rec = read_record("velocity_step")
    sc = stzfield.load_scene("lab_velocity_step")
    free = ["material.eps0", "material.chi_hat0"]
    ref = fit(sc, rec, free, profile_points=0)
    cache = tmp_path / "runs.npz"
    orig, count = fitmod.evaluate, {"n": 0}

    def interrupting(*a):
        count["n"] += 1
        if count["n"] > 15:
            raise KeyboardInterrupt
        return orig(*a)

    monkeypatch.setattr(fitmod, "evaluate", interrupting)
    with pytest.raises(KeyboardInterrupt):
        fit(sc, rec, free, profile_points=0, cache=cache)
    monkeypatch.setattr(fitmod, "evaluate", orig)
    assert cache.exists()
    again = fit(sc, rec, free, profile_points=0, cache=cache)
    np.testing.assert_array_equal(again.x, ref.x)
    assert again.runs == ref.runs - 15
    third = fit(sc, rec, free, profile_points=0, cache=cache)
    assert third.runs == 0 and np.array_equal(third.x, ref.x)
