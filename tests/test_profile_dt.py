"""output.profile_dt: fewer stored profiles, the same scalars, exact resume, honest readers."""

import h5py
import numpy as np
import pytest

import stzfield
from stzfield.errors import OutputError
from stzfield.output import estimate_size, profile_rows, read_output

BAND = ["grid.n=48", "loading.duration=0.012"]  # shear_band_h1mm through its first events
SCALARS = ("t", "mu", "slip", "slip_rate", "p", "rho_factor", "band_center", "band_width",
           "localization_index", "peak_to_mean")


def band(tmp_path, name, *over):
    scene = stzfield.load_scene("shear_band_h1mm", [*BAND, *over])
    return read_output(stzfield.run(scene, tmp_path / f"{name}.h5", progress=False))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    return band(tmp_path_factory.mktemp("full"), "full")


@pytest.mark.parametrize("pdt", [1e-3, 0.75e-3])
def test_scalars_unchanged_and_profiles_only_where_promised(tmp_path, full, pdt):
    d = band(tmp_path, "dec", f"output.profile_dt={pdt}")
    for k in SCALARS:
        np.testing.assert_array_equal(d[k], full[k], err_msg=k)
    kept = profile_rows(d)
    assert np.all(profile_rows(full)) and 0 < kept.sum() < 0.2 * kept.size
    for k in ("chi", "gamma_pl"):
        np.testing.assert_array_equal(d[k][kept], full[k][kept], err_msg=k)
        assert np.all(np.isnan(d[k][~kept]))
    # the regular grid is 12 µs (duration/1000); kept: t = 0, the first grid time at or
    # after each multiple of pdt, and the final state
    dt, T = 0.012 / 1000, 0.012
    want = {0.0, T} | {dt * np.ceil(j * pdt / dt - 1e-9) for j in range(1, int(T / pdt) + 1)}
    got = d["t"][kept]
    assert got.size == len(want)
    np.testing.assert_allclose(np.sort(got), np.sort(list(want)), rtol=0, atol=1e-15)


def test_file_is_smaller_and_the_estimate_follows(tmp_path, full):
    band(tmp_path, "dec", "output.profile_dt=1e-3")
    band(tmp_path, "again")
    small, big = (tmp_path / "dec.h5").stat().st_size, (tmp_path / "again.h5").stat().st_size
    assert small < 0.6 * big
    scene = stzfield.load_scene("shear_band_h1mm", BAND)
    assert (estimate_size(scene.derive(["output.profile_dt=1e-3"]))[1]
            < 0.5 * estimate_size(scene)[1])


def test_switching_times_keep_their_profiles(tmp_path):
    d = band(tmp_path, "vib", "output.profile_dt=0.005", "effects.vibration.enabled=true",
             "effects.vibration.rho=1e-4", "effects.vibration.schedule='windows'",
             "effects.vibration.windows=[[0.0031, 0.0047]]")
    got = d["t"][profile_rows(d)]
    dt = 0.012 / 1000  # the first grid time at or after 5 and 10 ms: 417 and 834 dt
    for t in (0.0, 0.0031, 0.0047, 417 * dt, 834 * dt, 0.012):
        assert np.min(np.abs(got - t)) < 1e-15, t


def test_resume_is_exact_with_decimated_profiles(tmp_path, monkeypatch):
    from interrupts import sigterm_run

    ref = band(tmp_path, "ref", "output.profile_dt=1e-3")
    scene = stzfield.load_scene("shear_band_h1mm", [*BAND, "output.profile_dt=1e-3"])
    out = tmp_path / "cut.h5"
    sigterm_run(monkeypatch, scene, out, lambda k, integ: k == ref["attrs"]["solver_steps"] // 2)
    assert read_output(out)["attrs"]["status"] == "interrupted"
    stzfield.run(resume=out, progress=False)
    d = read_output(out)
    for k in (*SCALARS, "chi", "gamma_pl"):
        np.testing.assert_array_equal(d[k], ref[k], err_msg=k)


def test_a_partly_nan_profile_row_is_damage(tmp_path):
    band(tmp_path, "dec", "output.profile_dt=1e-3")
    with h5py.File(tmp_path / "dec.h5", "r+") as f:
        row = int(np.flatnonzero(np.isnan(f["chi"][:, 0]))[0])
        f["chi"][row, 0] = 0.5
    with pytest.raises(OutputError, match="not valid"):
        read_output(tmp_path / "dec.h5")


def test_plots_and_xarray_read_decimated_files(tmp_path, capsys):
    from stzfield.plots import plot_run

    band(tmp_path, "dec", "output.profile_dt=2e-3")
    written = plot_run(tmp_path / "dec.h5")
    assert {p.name for p in written} >= {"dec_chi.png", "dec_gamma_pl.png", "dec_profiles.png"}
    assert "no profile stored" not in capsys.readouterr().err
    plot_run(tmp_path / "dec.h5", profile_times=[4e-3, 5.1e-3])  # profiles at 0, 2, 4, 6 ms
    err = capsys.readouterr().err
    assert "at t = 4 ms" not in err and "no profile stored at t = 5.1 ms; drawn the nearest, " \
        "t = 6" in err
    pytest.importorskip("xarray")
    ds = read_output(tmp_path / "dec.h5", as_xarray=True)
    assert ds.chi.dropna("t").sizes["t"] == 7  # 0, 2, ..., 12 ms


def test_profile_dt_beyond_the_duration_is_refused():
    with pytest.raises(stzfield.SceneError, match="output.profile_dt.*loading.duration"):
        stzfield.load_scene("shear_band_h1mm", [*BAND, "output.profile_dt=1"])


def test_a_finite_gamma_row_beside_a_nan_chi_row_is_damage(tmp_path):
    band(tmp_path, "dec", "output.profile_dt=1e-3")
    with h5py.File(tmp_path / "dec.h5", "r+") as f:
        row = int(np.flatnonzero(np.isnan(f["chi"][:, 0]))[0])
        f["gamma_pl"][row] = 1.0
    with pytest.raises(OutputError, match="not valid"):
        read_output(tmp_path / "dec.h5")


def test_plots_of_an_interrupted_file_with_only_the_initial_profile(tmp_path, monkeypatch):
    """Interrupted before its first kept profile after t = 0: one profile (none on a log
    time axis) is too few for the kymographs, which are skipped; the others are drawn."""
    from interrupts import sigterm_run

    from stzfield.plots import plot_run

    scene = stzfield.load_scene("shear_band_h1mm", [*BAND, "output.profile_dt=0.012"])
    sigterm_run(monkeypatch, scene, tmp_path / "cut.h5", lambda k, integ: k == 200)
    for log_time in (True, False):
        names = {p.name for p in plot_run(tmp_path / "cut.h5", log_time=log_time)}
        assert {"cut_stress.png", "cut_localization.png", "cut_profiles.png"} <= names
        assert not names & {"cut_chi.png", "cut_gamma_pl.png"}


def test_the_size_estimate_integrates_the_forcing():
    """∫|v|/p dt of the size estimate: exact for a velocity step and a normal-stress step
    (piecewise constant), below the old max|v|/min p × T bound."""
    from stzfield.loading import Loading
    from stzfield.output import _speed_over_p

    sc = stzfield.load_scene("shear_band_seeded", [
        "loading.duration=0.01", "loading.v=1.0", "loading.schedule=steps",
        "loading.points=[[0.004, 0.25]]", "loading.p_schedule=steps",
        "loading.p_points=[[0.006, 8e7]]"])
    got = _speed_over_p(Loading(sc), sc["loading.p"], 0.01)
    exact = 1.0 * 0.004 / 4e7 + 0.25 * 0.002 / 4e7 + 0.25 * 0.004 / 8e7
    assert got == pytest.approx(exact, rel=1e-12)
    assert got < 1.0 / 4e7 * 0.01
