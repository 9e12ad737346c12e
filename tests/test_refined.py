"""Refined grids (grid.spacing = "refined"): validation, the identities of the uniform grid,
convergence to the same solution as uniform grids, diagnostics, exact resume."""

import numpy as np
import pytest
from interrupts import sigterm_run

import stzfield
from stzfield.diagnostics import localization
from stzfield.integrators.base import integrate
from stzfield.integrators.rodas4 import Rodas4
from stzfield.profiles import initial_chi
from stzfield.runner import build_model
from stzfield.scene import SceneError

H = 1e-3
WINDOW = {"spacing": "refined", "refine_from": 3e-4, "refine_to": 7e-4, "refine_factor": 8.0,
          "refine_ramp": 3e-5}
BAND = {"loading": {"duration": 0.006},
        "initial": {"profile": "gaussian", "amplitude": 0.002, "width": 1e-4},
        "effects": {"diffusion": {"enabled": True, "length": 3e-5}}}


def band(n, grid=None, **solver):
    return stzfield.make_scene({**BAND, "grid": {"n": n, **(grid or {})},
                                "solver": {"rtol": 1e-8, "atol": 1e-11, **solver}})


@pytest.mark.parametrize("grid,words", [
    ({"refine_from": 7e-4, "refine_to": 3e-4}, ["grid.refine_to", "0.0003", "grid.refine_from"]),
    ({"refine_to": 2e-3}, ["grid.refine_to", "0.002", "loading.h = 0.001"]),
    ({"n": 1}, ["grid.n", "at least 2"]),
    ({"refine_factor": 0.5}, ["grid.refine_factor", "0.5", "from 1 to 1000"]),
    ({"spacing": "adaptive"}, ["grid.spacing", "'adaptive'", "'uniform', 'refined'"]),
    ({"spacing": "uniform"}, ["set but not used", "grid.spacing = 'refined'"]),
])
def test_bad_refined_grids_are_refused_before_compute(grid, words):
    with pytest.raises(SceneError) as err:
        stzfield.make_scene({"grid": {"n": 16, **WINDOW, **grid}})
    for w in words:
        assert w in str(err.value)


def test_a_ramp_that_collapses_cells_is_refused(tmp_path):
    scene = stzfield.make_scene({"grid": {"n": 16, "spacing": "refined", "refine_to": 3e-4,
                                          "refine_ramp": 5e-324}})
    with pytest.raises(SceneError, match="grid.refine_ramp.*zero width"):
        stzfield.run(scene, tmp_path / "r.h5", progress=False)
    assert not list(tmp_path.iterdir())


def test_noise_profile_and_trackers_are_refused_on_refined_grids(tmp_path):
    with pytest.raises(SceneError, match="noise"):
        stzfield.make_scene({"grid": {"n": 16, **WINDOW}, "initial": {"profile": "noise"}})
    import pde

    with pytest.raises(SceneError, match="trackers"):
        stzfield.run(band(16, WINDOW), tmp_path / "t.h5", progress=False,
                     trackers=[pde.MemoryStorage().tracker(interrupts=1e-3)])
    assert not list(tmp_path.iterdir())


def test_uniform_layer_on_a_refined_grid_is_the_homogeneous_model(tmp_path):
    common = {"loading": {"duration": 0.008}, "solver": {"rtol": 1e-7}}
    one = stzfield.read_output(stzfield.run(stzfield.make_scene({**common, "grid": {"n": 1}}),
                                            tmp_path / "1.h5", progress=False))
    many = stzfield.read_output(stzfield.run(stzfield.make_scene(
        {**common, "grid": {"n": 48, **WINDOW},
         "effects": {"diffusion": {"enabled": True, "D0": 1e-6}}}), tmp_path / "48.h5",
        progress=False))
    assert np.ptp(many["dz"]) > 5e-5  # the grid is refined ...
    assert np.all(np.ptp(many["chi"], axis=1) == 0)  # ... and the layer stays exactly uniform
    np.testing.assert_allclose(many["mu"], one["mu"], rtol=0, atol=1e-7)


def test_refined_grid_conserves_total_chi_without_shear():
    scene = stzfield.make_scene({"grid": {"n": 64, **WINDOW},
                                 "loading": {"v": 0.0, "duration": 1e-3},
                                 "initial": {"mu": 0.0, "profile": "step", "amplitude": 0.05},
                                 "effects": {"diffusion": {"enabled": True, "D0": 1e-4}}})
    m = build_model(scene)
    dz = m.layout.dz
    y0 = np.r_[initial_chi(scene), 0.0, 0.0]
    integ = integrate(Rodas4(m, 0.0, y0, 1e-3, rtol=1e-8, atol=1e-12))
    assert np.ptp(integ.y[:64]) < 0.5 * np.ptp(y0[:64])
    assert integ.y[:64] @ dz == pytest.approx(y0[:64] @ dz, rel=1e-13)


def _events(d):
    from stzfield.accuracy import measures

    m = measures(d)
    return np.array([m["event 1 time"][0], m["event 1 peak_slip_rate"][0],
                     m["event 1 band_width"][0]])


def test_refined_and_uniform_grids_converge_to_the_same_band(tmp_path):
    """Against a uniform 512-cell reference, 32 refined cells (the window holds 84 % of
    them: cells as narrow as 64 uniform ones there) beat 32 uniform cells and match 64 on
    event time, peak slip rate and band width; refining the refined grid converges."""
    def run(n, grid=None):
        return _events(stzfield.read_output(stzfield.run(band(n, grid), tmp_path / f"{n}{bool(grid)}.h5",
                                                         progress=False)))

    ref = run(512)
    scale = np.abs(ref)
    err = {k: np.abs(v - ref) / scale for k, v in
           {"u32": run(32), "u64": run(64), "r32": run(32, WINDOW), "r64": run(64, WINDOW)}.items()}
    assert np.all(err["r32"] < err["u32"]) and np.all(err["r32"] < 1.5 * err["u64"]), err
    assert np.all(err["r64"] < 0.5 * err["r32"]), err


def test_localization_on_cells_of_any_width():
    rng = np.random.default_rng(3)
    g = rng.random(40)
    uniform = localization(g, 0.01)
    cells = localization(g, 0.01, np.full(40, 0.01 / 40))
    np.testing.assert_allclose(cells, uniform, rtol=1e-12)
    from stzfield.layout import refined_edges

    e = refined_edges(200, 0.01, 0.004, 0.006, 10.0)
    z, dz = 0.5 * (e[1:] + e[:-1]), np.diff(e)
    sigma = 2e-4
    c, w, li, _ = localization(np.exp(-((z - 0.0051) ** 2) / (2 * sigma**2)), 0.01, dz)
    assert c == pytest.approx(0.0051, rel=1e-6)
    assert w == pytest.approx(2 * np.sqrt(2 * np.log(2)) * sigma, rel=2e-3)
    assert li == pytest.approx(2 * 1.6449 * sigma / 0.01, rel=2e-2)  # 90 % of a Gaussian: ±1.645σ


def test_refined_file_stores_cell_widths_and_resumes_exactly(tmp_path, monkeypatch):
    scene = band(48, WINDOW, rtol=1e-6, atol=1e-9)
    ref = stzfield.read_output(stzfield.run(scene, tmp_path / "ref.h5", progress=False))
    assert ref["dz"].sum() == pytest.approx(H, rel=1e-14)
    np.testing.assert_allclose(ref["z"], np.cumsum(ref["dz"]) - 0.5 * ref["dz"], rtol=1e-12)
    np.testing.assert_allclose(ref["slip_rate"], H * (ref["gamma_pl"] @ ref["dz"]) / H, rtol=1e-12)
    out, half = tmp_path / "cut.h5", ref["attrs"]["solver_steps"] // 2
    sigterm_run(monkeypatch, scene, out, lambda k, integ: k == half)
    stzfield.run(resume=out, progress=False)
    got = stzfield.read_output(out)
    for k in ("t", "mu", "chi", "gamma_pl", "dz", "band_width", "slip_rate", "slip"):
        np.testing.assert_array_equal(got[k], ref[k])
