"""The benchmark compares right answers: every method reaches the reference on a short
window within its tolerance's expected error; presets map to the documented settings."""

from pathlib import Path

import numpy as np
import pytest

import stzfield
from stzfield import integrators
from stzfield.bench import floor_wall, run_method
from stzfield.diagnostics import first_event
from stzfield.scene import PRESETS

WINDOW = ["loading.duration=0.005", "effects.vibration.rho=5e-4"]  # first event at 3.2 ms


@pytest.fixture(scope="module")
def scene():
    return stzfield.load_scene(Path(__file__).resolve().parents[1] / "scenarios" / "paper_fig4_vibrated.toml", WINDOW + ["grid.n=4"])


@pytest.fixture(scope="module")
def reference(scene):
    return run_method(scene, "rodas4", 1e-11)[2]


@pytest.mark.parametrize("method", integrators.names())
def test_every_method_reaches_the_reference(scene, reference, method):
    rtol = 1e-7
    wall, stats, y, _ = run_method(scene, method, rtol, budget=120)
    n = scene["grid.n"]
    assert stats["nfev"] > 0 and wall > 0
    # global error after a slip event: within a few hundred times the local tolerance
    assert np.max(np.abs(y[:n] / reference[:n] - 1)) < 300 * rtol
    assert abs(y[n] - reference[n]) < 300 * rtol


def test_event_metrics_of_a_sampled_parabola():
    """The peak is a parabola between samples: the refined time and height are exact."""
    t = np.linspace(0, 1, 1001)
    par = 1 - 50 * (t - 0.4003) ** 2
    drop_end = 0.46
    mu = np.where(t <= 0.45, par, np.interp(t, [0.45, drop_end, 1.0],
                                            [1 - 50 * 0.0497**2, 0.5, 0.8]))
    m = first_event(t, mu)
    assert m["t_event"] == pytest.approx(0.4003, abs=1e-12)
    assert m["mu_peak"] == pytest.approx(1.0, abs=1e-12)
    assert m["stress_drop"] == pytest.approx(par[400] - 0.5, abs=1e-12)


def test_floor_is_fewest_steps_at_the_target_times_one_right_side():
    rows = [{"status": "ok", "method": "a", "steps": 50, "e": 1e-4},
            {"status": "ok", "method": "a", "steps": 80, "e": 1e-6},
            {"status": "ok", "method": "b", "steps": 60, "e": 1e-6},
            {"status": "failed", "method": "b"},
            {"status": "ok", "method": "c", "steps": 10, "e": 1e-2}]
    costs = {"rhs": 2e-6}
    assert floor_wall(rows, "e", 1e-5, costs) == (pytest.approx(60 * 2e-6), 60)
    assert floor_wall(rows, "e", 1e-3, costs) == (pytest.approx(50 * 2e-6), 50)
    assert floor_wall(rows, "e", 1e-8, costs) is None


def test_presets_set_tolerances_unless_given():
    s = stzfield.make_scene({"solver": {"preset": "draft"}})
    assert s["solver.rtol"] == PRESETS["draft"]["solver.rtol"] and s["grid.n"] == 1
    s = stzfield.make_scene({"solver": {"preset": "reference", "rtol": 1e-7},
                             "effects": {"diffusion": {"enabled": True}}})
    assert s["solver.rtol"] == 1e-7 and s["solver.atol"] == PRESETS["reference"]["solver.atol"]
    assert s["grid.n"] == PRESETS["reference"]["grid.n"]
    with pytest.raises(stzfield.SceneError, match="solver.preset"):
        stzfield.make_scene({"solver": {"preset": "fast"}})


def test_a_preset_given_as_an_override_sets_what_the_file_sets():
    """Every shipped scene sets its tolerances (and a band scene its grid.n): a preset given
    on top of the file (--set, a sweep's --vary) sets them, unless the overrides set them
    too; a preset in the same file as rtol leaves rtol. Before, the override did nothing
    (and on shear_band_seeded it set atol alone) while the file named the preset."""
    ref = PRESETS["reference"]
    for name in ("paper_fig4_unvibrated", "shear_band_seeded"):
        s = stzfield.load_scene(name, ["solver.preset=reference"])
        assert (s["solver.rtol"], s["solver.atol"]) == (ref["solver.rtol"], ref["solver.atol"])
    assert s["grid.n"] == ref["grid.n"]
    s = stzfield.load_scene("shear_band_seeded", ["solver.preset=draft", "solver.rtol=1e-7"])
    assert s["solver.rtol"] == 1e-7 and s["grid.n"] == PRESETS["draft"]["grid.n"]
    assert s.derive(["loading.v=0.2"])["solver.atol"] == PRESETS["draft"]["solver.atol"]
    own = stzfield.load_scene("shear_band_seeded")
    back = stzfield.make_scene({"solver": {"preset": "draft", "rtol": own["solver.rtol"]}})
    assert back["solver.rtol"] == own["solver.rtol"]
    # written out (a sweep's case file, a fit's fitted.toml), it still means the preset's values
    import tomllib

    from stzfield.sweep import _case_scene_text

    s = stzfield.load_scene("shear_band_seeded", ["solver.preset=draft"]).derive(["loading.v=0.2"])
    for text in (s.to_toml(only_given=True), _case_scene_text(s)):
        again = stzfield.make_scene(tomllib.loads(text))
        assert {k: again[k] for k in PRESETS["draft"]} == PRESETS["draft"]
    assert s.derive(["solver.preset=reference"])["solver.rtol"] == ref["solver.rtol"]


def test_space_convergence_on_coarse_grids():
    """The grid study runs end to end (through run()) and reports errors against the finest."""
    from stzfield.bench import space_convergence

    rows = space_convergence(ns=(16, 32, 64), rtol=1e-7, log=lambda *a: None)
    assert [r["n"] for r in rows] == [16, 32, 64]
    assert rows[0]["err_mu"] > rows[1]["err_mu"] > 0 and rows[-1]["err_mu"] == 0
    assert all(r["wall"] > 0 for r in rows) and all(r["width"] > 0 for r in rows[1:])


def test_cvode_runs_one_openmp_thread_unless_told():
    """The OpenMP runtime of scikit-sundae spins idle threads on a busy machine: stzfield
    sets OMP_NUM_THREADS=1 where unset, before sksundae loads, and keeps a user's value."""
    import os
    import subprocess
    import sys

    code = ("import os, stzfield\n"
            "from stzfield.bench import run_method\n"
            "s = stzfield.load_scene('paper_fig4_vibrated', ['loading.duration=0.001'])\n"
            "run_method(s, 'cvode', 1e-6)\n"
            "print(os.environ['OMP_NUM_THREADS'])\n")
    for given, expect in ((None, "1"), ("2", "2")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
        if given:
            env["OMP_NUM_THREADS"] = given
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=300, check=True).stdout
        assert out.split()[-1] == expect


@pytest.mark.parametrize("method", ["cvode", "cvode-sparse", "cvode-dense"])
def test_cvode_set_ups_warn_of_nothing(tmp_path, method):
    """A CVODE run says nothing beyond its own output: scikit-sundae's warning that a
    sparsity pattern given with a Jacobian function is not used for finite differences
    (what stzfield wants) is not shown to the user."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stzfield.run(None, tmp_path / "c.h5", progress=False,
                     overrides=[f"solver.method={method}", "loading.duration=2e-4",
                                "grid.n=16"])
    assert stzfield.read_output(tmp_path / "c.h5")["attrs"]["status"] == "complete"
