"""grid.spacing = 'moving' in ``stzfield.run``: the file holds the moving mesh's own run
(bit for bit ``moving.simulate``), its cells per sample, consistent series; it resumes
exactly (also at a step of the forcing, where the mesh restarts), refuses what the mesh
does not simulate before any compute, plots on the moving cells, and its error estimate
brackets the error against an independent fine grid."""

import json

import h5py
import numpy as np
import pytest

import stzfield
from stzfield import accuracy, diagnostics, moving
from stzfield.cli import main
from stzfield.errors import OutputError, SceneError

from interrupts import sigterm_run


@pytest.fixture
def cli(tmp_path, monkeypatch, capsys):
    """cli(*argv) -> (exit status, stderr) in tmp_path; stderr one line, no traceback."""
    monkeypatch.chdir(tmp_path)

    def call(*argv):
        capsys.readouterr()
        rc = main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert "Traceback" not in err and err.strip().count("\n") == 0, err
        return rc, err
    return call


def scene(n=32, *sets):
    return stzfield.load_scene("shear_band_seeded", ["grid.spacing=moving", f"grid.n={n}",
                                                     *sets])


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The seeded band on 32 moving cells, as ``run`` writes it."""
    path = tmp_path_factory.mktemp("moving") / "ref.h5"
    return path, stzfield.read_output(stzfield.run(scene(), path, progress=False))


def test_the_file_holds_the_moving_meshs_own_run(ref):
    path, d = ref
    sc = scene()
    res = moving.simulate(sc, sc["grid.mesh_tau"], sc["grid.mesh_beta"], sc["grid.mesh_cap"])
    lay = res["model"].layout
    assert d["attrs"]["status"] == "complete"
    assert np.array_equal(d["chi"][-1], lay.chi(res["y"]))
    assert np.array_equal(d["z_edges"][-1], lay.nodes(res["y"]))
    assert d["mu"][-1] == lay.mu(res["y"]) and d["slip"][-1] == lay.slip(res["y"])
    for k, v in res["stats"].items():
        assert d["attrs"][f"solver_{k}"] == v
    # the stress peaks the sampler found are the extrema the mesh's own steps located
    peaks, _ = diagnostics.stress_events(d["t"], d["mu"])
    maxima = res["extrema_t"][res["extrema_kind"] > 0]
    assert len(peaks) >= 2
    assert all(np.min(np.abs(maxima - d["t"][k])) == 0.0 for k in peaks)


def test_cells_per_sample_and_consistent_series(ref):
    _, d = ref
    E, h = d["z_edges"], 0.01
    assert E.shape == (d["t"].size, 33)
    assert np.all(E[:, 0] == 0.0) and np.all(E[:, -1] == h) and np.all(np.diff(E, axis=1) > 0)
    assert np.array_equal(E[0], np.linspace(0.0, h, 33))  # N uniform cells at the start
    assert np.ptp(np.diff(E[-1])) > 0.1 * h / 32  # the mesh did move
    dz = np.diff(E, axis=1)
    np.testing.assert_allclose(d["slip_rate"], (d["gamma_pl"] * dz).sum(axis=1), rtol=1e-12)
    # the slip integrated with the state against the stored slip rate (trapezoids)
    t, s = d["t"], d["slip"]
    steady = np.diff(t) < 2e-6
    inc = 0.5 * (d["slip_rate"][1:] + d["slip_rate"][:-1]) * np.diff(t)
    np.testing.assert_allclose(np.sum(inc[steady]), np.sum(np.diff(s)[steady]), rtol=2e-2)
    one = diagnostics.localization(d["gamma_pl"][-1], h, dz[-1])
    assert d["band_width"][-1] == pytest.approx(one[1], rel=1e-12)
    assert d["band_center"][-1] == pytest.approx(one[0], rel=1e-12)


def test_localization_series_takes_a_row_of_widths_per_sample():
    rng = np.random.default_rng(3)
    G = rng.random((40, 12)) ** 6
    G[5] = 0.0
    D = rng.random((40, 12))
    D /= D.sum(axis=1, keepdims=True)
    got = diagnostics.localization_series(G, 1.0, D)
    for r in range(40):
        for name, v in zip(diagnostics.NAMES, diagnostics.localization(G[r], 1.0, D[r])):
            assert got[name][r] == pytest.approx(v, rel=1e-12, nan_ok=True)


def test_an_interrupted_moving_run_resumes_exactly(ref, tmp_path, monkeypatch):
    _, d = ref
    out = tmp_path / "cut.h5"
    err = sigterm_run(monkeypatch, scene(), out, lambda k, integ: k == d["attrs"]["solver_steps"] // 2)
    assert "resume" in str(err)
    assert stzfield.file_info(out)["status"] == "interrupted"
    part = stzfield.read_output(out)
    assert 0 < part["t"][-1] < 0.012 and part["z_edges"].shape[0] == part["t"].size
    stzfield.run(resume=out, progress=False)
    got = stzfield.read_output(out)
    for k in ("t", "mu", "slip", "slip_rate", "chi", "gamma_pl", "z_edges", "band_width"):
        assert np.array_equal(got[k], d[k], equal_nan=True), k
    assert got["attrs"]["solver_steps"] == d["attrs"]["solver_steps"]


def test_a_uniform_layer_on_the_moving_mesh_is_the_homogeneous_model(tmp_path):
    sets = ["initial.profile=uniform", "initial.chi=0.25", "loading.duration=0.004",
            "solver.rtol=1e-9", "solver.atol=1e-12", "effects.diffusion.enabled=false"]
    layer = stzfield.read_output(stzfield.run(scene(16, *sets), tmp_path / "m.h5", progress=False))
    one = stzfield.read_output(stzfield.run(
        stzfield.load_scene("shear_band_seeded", ["grid.n=1", *sets]), tmp_path / "1.h5",
        progress=False))
    # the mesh held still (samples between steps interpolate the nodes to round-off)
    assert np.abs(layer["z_edges"] - layer["z_edges"][0]).max() < 1e-15
    assert np.all(layer["chi"] == layer["chi"][:, :1])
    grid = np.linspace(0, 0.004, 401)
    for k in ("mu", "slip"):
        np.testing.assert_allclose(np.interp(grid, layer["t"], layer[k]),
                                   np.interp(grid, one["t"], one[k]), rtol=0,
                                   atol=1e-6 * np.abs(one[k]).max())


@pytest.mark.parametrize("sets, key", [
    (["solver.method=radau"], "solver.method"),
    (["grid.n=1"], "grid.n"),
    (["grid.mesh_tau=0"], "grid.mesh_tau"),
    (["grid.mesh_cap=0.5"], "grid.mesh_cap"),
    (["grid.mesh_beta=-1"], "grid.mesh_beta"),
])
def test_what_the_mesh_does_not_simulate_is_refused_before_any_compute(cli, tmp_path, sets, key):
    args = [a for s in ["grid.spacing=moving", *sets] for a in ("--set", s)]
    rc, err = cli("run", "shear_band_seeded", *args, "-o", "x.h5")
    assert rc == 2 and f"'{key}'" in err
    assert not (tmp_path / "x.h5").exists()
    with pytest.raises(SceneError, match=key):
        stzfield.run(scene(32, *sets), tmp_path / "y.h5", progress=False)
    assert not list(tmp_path.glob("*.h5")) and not list(tmp_path.glob(".*"))


def test_mesh_keys_on_a_fixed_grid_are_refused():
    with pytest.raises(SceneError, match="grid.mesh_tau"):
        stzfield.load_scene("shear_band_seeded", ["grid.mesh_tau=1e-2"])


def test_simulate_refuses_a_moving_scene():
    from stzfield.runner import simulate

    with pytest.raises(SceneError, match="grid.spacing"):
        simulate(scene(), [0.0, 0.001])


def test_trackers_are_refused_on_a_moving_mesh(tmp_path):
    import pde

    with pytest.raises(SceneError, match="'moving'"):
        stzfield.run(scene(), tmp_path / "t.h5", progress=False,
                     trackers=[pde.trackers.CallbackTracker(lambda s, t: None, interrupts=1e-3)])


def test_the_file_names_its_edges_for_xarray_and_refuses_damage(ref, tmp_path):
    path, d = ref
    with h5py.File(path) as f:
        assert f["z_edges"].attrs["units"] == "m"
        assert [list(dim.keys()) for dim in f["z_edges"].dims] == [["t"], ["node"]]
        assert f["checkpoint"].shape[1] == len(f["checkpoint"].attrs["slots"].split(",")) + 65
    xr = pytest.importorskip("xarray")
    ds = stzfield.read_output(path, as_xarray=True)
    assert isinstance(ds, xr.Dataset) and ds["z_edges"].dims == ("t", "node")
    for damage in ("drop", "disorder"):
        bad = tmp_path / f"{damage}.h5"
        bad.write_bytes(path.read_bytes())
        with h5py.File(bad, "r+") as f:
            if damage == "drop":
                del f["z_edges"]
            else:
                f["z_edges"][3, 5] = 1.0
        with pytest.raises(OutputError, match="damaged"):
            stzfield.read_output(bad)


DAMAGE = {
    "shortened": lambda f: f["z_edges"].resize(f["z_edges"].shape[0] - 5, axis=0),
    "chi shortened": lambda f: f["chi"].resize(f["chi"].shape[0] - 5, axis=0),
    "top edge not h": lambda f: f["z_edges"].__setitem__((3, -1), 0.02),
    "bottom edge not 0": lambda f: f["z_edges"].__setitem__((3, 0), 1e-5),
    "a NaN edge": lambda f: f["z_edges"].__setitem__((7, 3), np.nan),
    "a NaN chi": lambda f: f["chi"].__setitem__((7, 3), np.nan),
}


@pytest.fixture(scope="module")
def cut(tmp_path_factory):
    """A moving-mesh run stopped by SIGTERM after 300 steps."""
    path = tmp_path_factory.mktemp("cut") / "cut.h5"
    mp = pytest.MonkeyPatch()
    sigterm_run(mp, scene(), path, lambda k, integ: k == 300)
    mp.undo()
    assert stzfield.file_info(path)["status"] == "interrupted"
    assert stzfield.file_info(path)["n_samples"] > 20
    return path


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_moving_file_is_refused_by_every_reader_and_by_resume(cut, tmp_path, cli,
                                                                       damage):
    """Read, info and resume each say 'damaged' in one line; resume changes nothing and
    leaves no half-made file (before, a shortened z_edges read back silently and resumed
    into a traceback, a NaN edge resumed into a 'complete' file no reader opened)."""
    bad = tmp_path / "bad.h5"
    bad.write_bytes(cut.read_bytes())
    with h5py.File(bad, "r+") as f:
        DAMAGE[damage](f)
    before = bad.read_bytes()
    with pytest.raises(OutputError, match="damaged"):
        stzfield.read_output(bad)
    rc, err = cli("run", "--resume", bad)
    assert rc == 2 and "damaged" in err
    assert bad.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["bad.h5"]
    if "shortened" in damage:
        rc, err = cli("info", bad)
        assert rc == 2 and "damaged" in err


def test_lab_protocols_refuse_a_moving_scene_naming_it(cli, tmp_path):
    for kind in ("step", "shs", "steady"):
        rc, err = cli("lab", kind, "shear_band_seeded", "--set", "grid.spacing=moving",
                      "--set", "grid.n=32", "-o", "lab")
        assert rc == 2 and "'grid.spacing' = 'moving': a lab protocol" in err
    assert not (tmp_path / "lab").exists()


def test_the_size_limit_says_that_every_sample_keeps_its_edges():
    from stzfield.runner import check_size

    with pytest.raises(SceneError, match="every sample keeps its N \\+ 1 cell edges"):
        check_size(scene(1_000_000, "output.profile_dt=0.012"))


def test_plots_draw_each_samples_cells(ref, tmp_path, monkeypatch):
    from stzfield import plots

    path, d = ref
    seen = []
    real = plots._cell_grid
    monkeypatch.setattr(plots, "_cell_grid", lambda dd, rows: seen.append(real(dd, rows)) or seen[-1])
    copy = tmp_path / "p.h5"
    copy.write_bytes(path.read_bytes())
    written = plots.plot_run(copy)
    assert {p.name for p in written} >= {"p_chi.png", "p_gamma_pl.png", "p_profiles.png"}
    T, Z = seen[0]
    rows = plots.profile_rows(d)
    E, t = d["z_edges"][rows], d["t"][rows]
    assert Z.shape == T.shape == (t.size + 1, 33)
    np.testing.assert_array_equal(Z[1:-1], 0.5e3 * (E[1:] + E[:-1]))
    np.testing.assert_array_equal(Z[[0, -1]], 1e3 * E[[0, -1]])
    np.testing.assert_array_equal(T[1:-1, 0], 0.5e3 * (t[1:] + t[:-1]))


def test_remap_is_exact_and_conservative():
    rng = np.random.default_rng(0)
    src = np.r_[0.0, np.sort(rng.random(40)), 1.0]
    chi = rng.random(41) + 0.1
    np.testing.assert_allclose(accuracy._remap(chi, src, src), chi, rtol=1e-12)
    dst = np.linspace(0.0, 1.0, 9)
    got = accuracy._remap(chi, src, dst)
    assert np.dot(got, np.diff(dst)) == pytest.approx(np.dot(chi, np.diff(src)), rel=1e-13)
    # a constant field stays constant, a field on nested cells averages as on fixed grids
    assert np.allclose(accuracy._remap(np.full(41, 0.3), src, dst), 0.3, rtol=1e-13)
    fine = np.linspace(0.0, 1.0, 17)
    c = rng.random(16)
    np.testing.assert_allclose(accuracy._remap(c, fine, dst), accuracy._coarsen(c, 8), rtol=1e-12)


def test_the_error_estimate_brackets_the_error_against_a_fine_fixed_grid(tmp_path):
    """The first event of the seeded band on 32 and 64 moving cells at rtol 1e-6: the
    estimate (companions on 2N moving cells) against uniform N = 512 at rtol 1e-8, which
    is within 1e-9 s, 2e-7 of μ, 0.7 m/s and 3e-7 m of a moving N = 512 run at rtol 1e-9
    (measured, not run here: 330 s)."""
    short = ["loading.duration=0.006"]
    fine = stzfield.read_output(stzfield.run(stzfield.load_scene(
        "shear_band_seeded", [*short, "grid.n=512", "solver.rtol=1e-8", "solver.atol=1e-11"]),
        tmp_path / "fine.h5", progress=False))
    truth = accuracy.measures(fine)
    for n in (32, 64):
        path = stzfield.run(scene(n, *short, "accuracy.estimate=true"), tmp_path / f"{n}.h5",
                            progress=False)
        rows = {r["quantity"]: r for r in json.loads(
            stzfield.read_output(path)["attrs"]["error_estimate"])["rows"]}
        assert rows["event 1 time"]["space_error"] > 0
        for q in ("time", "peak_mu", "stress_drop", "peak_slip_rate", "end_time", "band_width"):
            r = rows[f"event 1 {q}"]
            true = abs(r["value"] - truth[f"event 1 {q}"][0])
            assert true <= r["estimate"] <= max(20 * true, 1e-12), (n, q, true, r["estimate"])


def test_fits_and_stability_maps_refuse_a_moving_scene():
    from stzfield.fit import make_problem
    from stzfield.records import read_record
    from stzfield.stability import stability_map

    rec = read_record("stick_slip_events")
    sc = stzfield.load_scene(rec.meta["scene"], ["grid.spacing=moving", "grid.n=8"])
    with pytest.raises(SceneError, match="a fit runs fixed grids"):
        make_problem(sc, rec, ["material.eps0"])
    with pytest.raises(SceneError, match="stability analysis runs fixed grids"):
        stability_map(scene(8), [0.1, 1.0], [1e9, 1e10])


def test_the_steps_plastic_rate_is_the_models_bit_for_bit():
    """``MovingRodas4.plastic_rate_now`` (from the step's last Jacobian) is what the sampler
    would compute at the step's end; None after the last step."""
    sc = scene(32, "loading.duration=0.006")
    model = moving.MeshModel.of(sc)
    integ = moving.MovingRodas4(model, 0.0, model.initial_state(sc), 0.006, 1e-6, 1e-9)
    flowing = 0
    while integ.t < integ.t_bound:
        integ.step()
        now = integ.plastic_rate_now()
        if integ.t < integ.t_bound:
            assert np.array_equal(now, model.plastic_rate(integ.y, t=integ.t))
            flowing += bool(np.any(now > 0))
    assert now is None and flowing > 100


STEPS = ["loading.schedule=steps", "loading.points=[[0.0015, 3.0], [0.003, 0.5]]",
         "loading.p_schedule=steps", "loading.p_points=[[0.0025, 4.4e7]]"]


RAMPS = ["loading.schedule=ramp", "loading.points=[[0.001, 1.0], [0.002, 3.0], [0.003, 0.2]]",
         "loading.p_schedule=ramp", "loading.p_points=[[0.001, 4e7], [0.003, 5e7]]"]


@pytest.mark.parametrize("forcing", [STEPS, RAMPS, ["loading.oscillation_amplitude=0.5",
                                                    "loading.oscillation_period=0.001"]])
def test_forcing_on_a_uniform_layer_is_the_homogeneous_models(tmp_path, forcing):
    """Velocity and normal-stress steps and ramps (the mesh restarts at each switch), and an
    oscillating load: a uniform layer on the moving mesh against N = 1 with the same
    forcing, and a sample at every switch."""
    sets = ["initial.profile=uniform", "initial.chi=0.25", "loading.duration=0.004",
            "solver.rtol=1e-9", "solver.atol=1e-12", "effects.diffusion.enabled=false",
            *forcing]
    layer = stzfield.read_output(stzfield.run(scene(16, *sets), tmp_path / "m.h5", progress=False))
    one = stzfield.read_output(stzfield.run(
        stzfield.load_scene("shear_band_seeded", ["grid.n=1", *sets]), tmp_path / "1.h5",
        progress=False))
    switches = {STEPS[0]: (0.0015, 0.0025, 0.003), RAMPS[0]: (0.001, 0.002, 0.003)}
    for t in switches.get(forcing[0], ()):
        assert t in layer["t"] and t in one["t"]
    np.testing.assert_array_equal(layer["p"][-1], one["p"][-1])
    assert np.all(layer["chi"] == layer["chi"][:, :1])
    common, i, j = np.intersect1d(one["t"], layer["t"], return_indices=True)
    assert common.size > 100
    for k in ("mu", "slip"):
        np.testing.assert_allclose(layer[k][j], one[k][i], rtol=0,
                                   atol=1e-6 * np.abs(one[k]).max())


def test_a_band_resumes_exactly_at_a_normal_stress_step(tmp_path, monkeypatch):
    """Interrupted at the sample of the step (the state before the jump of μ): the resumed
    run applies the jump once and equals the uninterrupted run bit for bit."""
    sc = scene(32, "loading.duration=0.008", "loading.p_schedule=steps",
               "loading.p_points=[[0.005, 4.4e7]]")
    ref = stzfield.read_output(stzfield.run(sc, tmp_path / "ref.h5", progress=False))
    assert ref["p"][-1] == 4.4e7 and np.ptp(np.diff(ref["z_edges"][-1])) > 0
    out = tmp_path / "cut.h5"
    sigterm_run(monkeypatch, sc, out, lambda k, integ: getattr(integ, "at_break", False))
    assert stzfield.file_info(out)["t_reached"] == 0.005
    stzfield.run(resume=out, progress=False)
    got = stzfield.read_output(out)
    for k in ("t", "mu", "p", "slip", "chi", "z_edges"):
        assert np.array_equal(got[k], ref[k]), k


def test_simulate_refuses_switches_and_names_run():
    with pytest.raises(SceneError, match="stzfield run takes them"):
        moving.simulate(scene(16, *STEPS))


def vib_scene(n, *sets):
    return stzfield.load_scene("vibration_bottom_L0.2mm", ["grid.spacing=moving", f"grid.n={n}",
                                                           *sets])


def test_depth_varying_vibration_on_the_moving_mesh_converges_to_the_fixed_grid(tmp_path):
    """ρ = ρ_w e^{-z/L} g(t) at the moving cells' centres (vibration_bottom_L0.2mm, two
    events in 5 ms, rtol 1e-8): the event times on 32, 64, 128 moving cells approach those
    of 512 fixed uniform cells (themselves within 4e-9 s and 3e-7 s of 1024 cells)."""
    short = ["loading.duration=0.005", "solver.rtol=1e-8", "solver.atol=1e-11"]
    fine = accuracy.measures(stzfield.read_output(stzfield.run(
        stzfield.load_scene("vibration_bottom_L0.2mm", [*short, "grid.n=512"]),
        tmp_path / "fine.h5", progress=False)))
    errors = []
    for n in (32, 64, 128):
        d = stzfield.read_output(stzfield.run(vib_scene(n, *short), tmp_path / f"{n}.h5",
                                              progress=False))
        assert np.ptp(np.diff(d["z_edges"][-1])) > 0.2 * 1e-3 / n  # the cells did move
        m = accuracy.measures(d)
        errors.append([abs(m[f"event {k} time"][0] - fine[f"event {k} time"][0]) for k in (1, 2)])
    errors = np.array(errors)
    assert np.all(errors[1:] < 0.5 * errors[:-1]), errors
    assert errors[-1, 0] < 1e-6 and errors[-1, 1] < 5e-6, errors


def test_uniform_vibration_on_a_uniform_layer_is_the_homogeneous_models(tmp_path):
    sets = ["initial.profile=uniform", "loading.duration=0.006", "solver.rtol=1e-9",
            "solver.atol=1e-12", "effects.diffusion.enabled=false",
            "effects.vibration.profile=uniform", "effects.vibration.schedule=windows",
            "effects.vibration.windows=[[0.001, 0.004]]"]
    layer = stzfield.read_output(stzfield.run(vib_scene(16, *sets), tmp_path / "m.h5",
                                              progress=False))
    one = stzfield.read_output(stzfield.run(stzfield.load_scene(
        "vibration_bottom_L0.2mm", ["grid.n=1", *sets]), tmp_path / "1.h5", progress=False))
    assert np.all(layer["chi"] == layer["chi"][:, :1])
    assert 0.001 in layer["t"] and 0.004 in layer["t"]
    common, i, j = np.intersect1d(one["t"], layer["t"], return_indices=True)
    assert common.size > 100
    for k in ("mu", "slip"):
        np.testing.assert_allclose(layer[k][j], one[k][i], rtol=0,
                                   atol=1e-6 * np.abs(one[k]).max())
    # inside the events the slip rate changes by orders of magnitude within the tolerance
    np.testing.assert_allclose(layer["slip_rate"][j], one["slip_rate"][i], rtol=1e-4)


def test_a_vibrated_band_resumes_exactly_where_the_vibration_switches_off(tmp_path, monkeypatch):
    sc = vib_scene(32, "loading.duration=0.004", "effects.vibration.schedule=windows",
                   "effects.vibration.windows=[[0.0, 0.002]]")
    ref = stzfield.read_output(stzfield.run(sc, tmp_path / "ref.h5", progress=False))
    out = tmp_path / "cut.h5"
    sigterm_run(monkeypatch, sc, out, lambda k, integ: getattr(integ, "at_break", False))
    assert stzfield.file_info(out)["t_reached"] == 0.002
    stzfield.run(resume=out, progress=False)
    got = stzfield.read_output(out)
    for k in ("t", "mu", "slip", "slip_rate", "chi", "gamma_pl", "z_edges", "rho_factor"):
        assert np.array_equal(got[k], ref[k]), k


def test_a_vibration_table_must_cover_the_layer_on_a_moving_mesh(tmp_path, cli):
    table = tmp_path / "f.txt"
    table.write_text("0.0001 1.0\n0.0009 0.2\n")  # covers the cell centres of N = 4, not [0, h]
    sets = ["effects.vibration.profile=table", f"effects.vibration.profile_table={str(table)!r}",
            "grid.n=4"]
    stzfield.load_scene("vibration_bottom_L0.2mm", sets)  # a fixed grid takes it
    args = [a for s in ["grid.spacing=moving", *sets] for a in ("--set", s)]
    rc, err = cli("run", "vibration_bottom_L0.2mm", *args, "-o", "x.h5")
    assert rc == 2 and "effects.vibration.profile_table" in err and "whole layer" in err
    assert not (tmp_path / "x.h5").exists()


def test_a_schedule_cannot_push_the_vibration_beyond_its_range():
    with pytest.raises(SceneError, match="effects.vibration.points.*rho = 1000"):
        stzfield.load_scene("vibration_bottom_L0.2mm", ["effects.vibration.schedule=steps",
                                                        "effects.vibration.points=[[0.001, 1e200]]"])
    stzfield.load_scene("vibration_bottom_L0.2mm", ["effects.vibration.schedule=steps",
                                                    "effects.vibration.points=[[0.001, 1000]]"])


@pytest.mark.parametrize("how", ["crossed nodes", "chi <= 0", "node beyond h"])
def test_a_checkpoint_with_an_impossible_state_is_not_resumed(cut, tmp_path, cli, how):
    """Damage with a matching checksum (so the slot reads as valid): refused before any
    compute, the file unchanged (before, it computed and ended 'failed')."""
    from stzfield.output import Checkpoint, _slots

    bad = tmp_path / "bad.h5"
    bad.write_bytes(cut.read_bytes())
    with h5py.File(bad, "r+") as f:
        rows = f["checkpoint"][()]
        ck, seq = Checkpoint.from_rows(rows, _slots(f["checkpoint"]))
        y = ck.y
        if how == "crossed nodes":
            y[1], y[3] = y[3], y[1]
        elif how == "chi <= 0":
            y[4] = -0.1
        else:
            y[2 * 32 - 3] = 0.02
        slot = int(np.argmax(rows[:, 0] == seq))
        f["checkpoint"][slot] = ck.row(seq)
    before = bad.read_bytes()
    rc, err = cli("run", "--resume", bad)
    assert rc == 2 and "checkpoint holds a state no run can be in" in err
    assert bad.read_bytes() == before


def test_a_dataset_that_is_not_numbers_is_damage(ref, tmp_path, cli):
    bad = tmp_path / "bytes.h5"
    bad.write_bytes(ref[0].read_bytes())
    with h5py.File(bad, "r+") as f:
        shape = f["z_edges"].shape
        del f["z_edges"]
        f.create_dataset("z_edges", data=np.full(shape, b"x"), maxshape=(None, shape[1]))
    with pytest.raises(OutputError, match="'z_edges' is not numbers"):
        stzfield.read_output(bad)
    rc, err = cli("info", bad)
    assert rc == 2 and "not numbers" in err


def test_a_failure_on_the_moving_mesh_suggests_what_a_resume_can_change(tmp_path, monkeypatch):
    from stzfield.errors import SolverError

    real, calls = moving.MovingRodas4.step, {"n": 0}

    def failing(self):
        calls["n"] += 1
        if calls["n"] == 50:
            raise SolverError("step size collapsed on the moving mesh.")
        real(self)

    monkeypatch.setattr(moving.MovingRodas4, "step", failing)
    out = tmp_path / "f.h5"
    with pytest.raises(SolverError) as err:
        stzfield.run(scene(), out, progress=False)
    text = str(err.value)
    assert "grid.mesh_*" in text and "radau" not in text
    assert "mesh. Every sample" in text  # one full stop (before: '..')
    assert stzfield.file_info(out)["status"] == "failed"
    monkeypatch.undo()
    stzfield.run(resume=out, progress=False)
    assert stzfield.read_output(out)["attrs"]["status"] == "complete"


def test_a_damaged_newest_checkpoint_is_named_and_the_older_one_resumes(cut, ref, tmp_path):
    """Its checksum fails, so the older slot vouches: info says so (before, it reported the
    older t next to the run's own 'interrupted at' a later t), and the resume from there
    ends in the uninterrupted run's file."""
    bad = tmp_path / "bad.h5"
    bad.write_bytes(cut.read_bytes())
    with h5py.File(bad, "r+") as f:
        rows = f["checkpoint"][()]
        newest = int(np.nanargmax(rows[:, 0]))
        row = rows[newest].copy()
        row[5] = np.nan
        f["checkpoint"][newest] = row
    info = stzfield.file_info(bad)
    assert "newest checkpoint is damaged" in info["error"]
    assert info["t_reached"] < stzfield.file_info(cut)["t_reached"]
    stzfield.run(resume=bad, progress=False)
    got = stzfield.read_output(bad)
    for k in ("t", "mu", "chi", "z_edges"):
        assert np.array_equal(got[k], ref[1][k]), k
