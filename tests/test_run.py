"""Runs end to end: output layout, slip identity, event sampling, methods, hard scenes, CLI."""

import json
import os
import re
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import reference

import stzfield
from stzfield.cli import main
from stzfield.output import read_output
from stzfield.errors import SolverError


def run(tmp_path, name="r", **sections):
    scene = stzfield.make_scene(sections, name=name)
    return read_output(stzfield.run(scene, tmp_path / f"{name}.h5", progress=False)), scene


def slip_identity_error(d, scene):
    """max |slip - [v t - (h p/G)(μ - μ(0))]| relative to the imposed displacement |v| t."""
    v, h = scene["loading.v"], scene["loading.h"]
    hp_G = h * scene["loading.p"] / scene["material.G"]
    expected = v * d["t"] - hp_G * (d["mu"] - d["mu"][0])
    return np.max(np.abs(d["slip"] - expected)) / (abs(v) * d["t"][-1])


def test_output_layout_and_metadata(tmp_path):
    d, scene = run(tmp_path, grid={"n": 4}, loading={"duration": 0.006})
    n = d["t"].size
    assert d["chi"].shape == d["gamma_pl"].shape == (n, 4)
    assert d["z"] == pytest.approx((np.arange(4) + 0.5) * 1e-3 / 4)
    assert np.all(np.diff(d["t"]) > 0) and d["t"][0] == 0 and d["t"][-1] == pytest.approx(0.006)
    a = d["attrs"]
    assert a["status"] == "complete" and a["version"] == stzfield.__version__
    assert __import__("json").loads(a["dependencies"])["numba"]
    assert stzfield.make_scene(__import__("tomllib").loads(a["scene"])) == scene
    for k in ("steps", "rejected", "nfev", "njev", "nlu", "wall_time"):
        assert a[f"solver_{k}"] > 0 or k == "rejected"
    np.testing.assert_allclose(d["slip_rate"], 1e-3 * d["gamma_pl"].mean(axis=1), rtol=1e-14)
    with h5py.File(tmp_path / "r.h5") as f:
        assert f["t"].attrs["units"] == "s" and f["gamma_pl"].attrs["units"] == "1/s"


@pytest.mark.parametrize("rtol", [1e-5, 1e-8])
def test_slip_identity(tmp_path, rtol):
    d, scene = run(tmp_path, loading={"duration": 0.012}, solver={"rtol": rtol})
    assert slip_identity_error(d, scene) < rtol


def test_sampling_resolves_every_peak_and_minimum(tmp_path):
    """Each stress peak and following minimum of the reference appears as a sample."""
    d, _ = run(tmp_path, loading={"duration": 0.012}, solver={"rtol": 1e-8, "atol": 1e-11})
    sol = reference.solve(0.012, rtol=1e-10)
    tt = np.linspace(0, 0.012, 200001)
    mu = sol.sol(tt)[0]
    i = np.flatnonzero((mu[1:-1] > mu[:-2]) & (mu[1:-1] >= mu[2:])) + 1
    j = np.flatnonzero((mu[1:-1] < mu[:-2]) & (mu[1:-1] <= mu[2:])) + 1
    assert len(i) >= 3 and len(j) >= 3
    for k in np.r_[i, j]:
        nearest = np.argmin(np.abs(d["t"] - tt[k]))
        assert abs(d["t"][nearest] - tt[k]) < 2e-7
        assert d["mu"][nearest] == pytest.approx(mu[k], abs=2e-4)


@pytest.mark.parametrize("method", ["bdf", "radau"])
def test_scipy_methods_agree_with_default(tmp_path, method):
    common = dict(loading={"duration": 0.008}, grid={"n": 3})
    d0, _ = run(tmp_path, "a", solver={"rtol": 1e-8, "atol": 1e-11}, **common)
    d1, scene = run(tmp_path, "b", solver={"method": method, "rtol": 1e-8, "atol": 1e-11}, **common)
    t = np.linspace(0, 0.008, 400)
    # compare away from the event instant where a tiny shift gives a large difference
    mu0, mu1 = np.interp(t, d0["t"], d0["mu"]), np.interp(t, d1["t"], d1["mu"])
    assert np.median(np.abs(mu0 - mu1)) < 1e-5
    assert d1["mu"][-1] == pytest.approx(d0["mu"][-1], abs=1e-4)
    assert slip_identity_error(d1, scene) < 1e-6


HARD = {
    "high_pressure": dict(loading={"p": 200e6, "duration": 0.004}),
    "fast_loading": dict(loading={"v": 10.0, "duration": 2e-4}),
    "unloading": dict(loading={"v": -0.1, "duration": 0.004}, initial={"mu": 0.5}),
    "negative_mu0": dict(initial={"mu": -0.4}, loading={"duration": 0.01}),
    "low_chi": dict(initial={"chi": 0.05}, loading={"duration": 0.004}),
    "high_chi": dict(initial={"chi": 1.0}, loading={"duration": 0.004}),
    "strong_vibration": dict(effects={"vibration": {"enabled": True, "rho": 1e-2}},
                             loading={"duration": 0.006}),
    "band_seedless_diffusion": dict(grid={"n": 16}, loading={"duration": 0.006},
                                    effects={"diffusion": {"enabled": True}}),
}


@pytest.mark.parametrize("case", HARD)
def test_hard_scenes_finish_finite_positive_and_consistent(tmp_path, case):
    d, scene = run(tmp_path, **HARD[case])
    assert d["attrs"]["status"] == "complete"
    for k in ("mu", "chi", "gamma_pl", "slip", "slip_rate"):
        assert np.all(np.isfinite(d[k])), k
    assert np.all(d["chi"] > 0)
    assert slip_identity_error(d, scene) < 1e-5


def test_failure_keeps_file_readable(tmp_path, monkeypatch):
    from interrupts import after_each_step

    def failing(k, integ):
        if k > 50:
            raise SolverError("injected failure")

    after_each_step(monkeypatch, failing)
    with pytest.raises(SolverError):
        stzfield.run(stzfield.make_scene(), tmp_path / "f.h5", progress=False)
    d = read_output(tmp_path / "f.h5")
    assert d["attrs"]["status"] == "failed" and "injected" in d["attrs"]["error"]
    assert d["t"].size > 1 and np.all(np.isfinite(d["mu"]))


def test_log_axes_are_labelled_without_mathtext():
    """``plots._plain_log_labels`` turns matplotlib's mathtext labels of log axes (and of
    log colour bars) into the same text without mathtext: 10⁻³, 2×10⁻³, −10⁻³."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from stzfield import plots

    fig, (ax, kym) = plt.subplots(1, 2)
    ax.semilogy([0, 1], [2e-3, 3e2])
    fig.colorbar(kym.pcolormesh(np.logspace(-4, 1, 4).reshape(2, 2), norm=LogNorm()), ax=kym)
    plots._plain_log_labels(fig)
    fig.canvas.draw()
    labels = [t.get_text() for a in fig.axes for t in a.get_yticklabels() if t.get_text()]
    plt.close(fig)
    assert labels and not any("$" in t for t in labels)
    assert {"10⁻²", "10⁰", "10²"} <= set(labels)
    f = plots._PlainLogFormatter()
    assert [f(x) for x in (1e-3, 2e-3, -1e-3, 1.0)] == ["10⁻³", "2×10⁻³", "−10⁻³", "10⁰"]


def test_cli_run_and_plot(tmp_path, capsys):
    out = tmp_path / "c.h5"
    assert main(["run", "--quiet", "-o", str(out), "--set", "loading.duration=0.006",
                 "--set", "grid.n=16", "--plot"]) == 0
    printed = capsys.readouterr().out.split()
    assert str(out) in printed
    for what in ("stress", "slip_rate", "chi"):
        png = tmp_path / f"c_{what}.png"
        assert png.exists() and png.stat().st_size > 5000
    assert read_output(out)["attrs"]["status"] == "complete"


def test_stzfield_scene_reproduces_the_run(tmp_path, capsys, monkeypatch):
    """`stzfield scene OUT.h5 -o S.toml` then `stzfield run S.toml` gives the same numbers;
    `stzfield scene NAME` prints a shipped scene."""
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--quiet", "-o", "a.h5", "--set", "loading.duration=0.004",
                 "--set", "grid.n=8", "--set", "initial.profile=gaussian",
                 "--set", "initial.amplitude=0.01", "--set", "initial.width=0.002",
                 "--set", "effects.diffusion.enabled=true"]) == 0
    assert main(["scene", "a.h5", "-o", "s.toml"]) == 0
    assert main(["scene", "a.h5", "-o", "s.toml"]) == 2  # no silent overwrite
    (tmp_path / "s.toml").write_text("[grid]\nn = 3\n")  # a scene: --force replaces it,
    (tmp_path / "s.toml").chmod(0o600)  # keeping its permissions
    (tmp_path / "link.toml").symlink_to("s.toml")  # through a link, as a plain write would
    (tmp_path / "dangling.toml").symlink_to("gone.toml")
    assert main(["scene", "a.h5", "-o", "dangling.toml"]) == 2  # an existing name
    assert main(["scene", "a.h5", "-o", "link.toml", "--force"]) == 0
    assert (tmp_path / "link.toml").is_symlink() and (tmp_path / "s.toml").stat().st_mode & 0o777 == 0o600
    assert main(["scene", "a.h5", "-o", "dangling.toml", "--force"]) == 0
    assert (tmp_path / "dangling.toml").is_symlink() and (tmp_path / "gone.toml").is_file()
    assert (tmp_path / "gone.toml").read_text() == (tmp_path / "s.toml").read_text()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert main(["scene", "a.h5", "-o", "s.txt"]) == 2
    assert main(["run", "--quiet", "s.toml", "-o", "b.h5"]) == 0
    a, b = read_output(tmp_path / "a.h5"), read_output(tmp_path / "b.h5")
    np.testing.assert_array_equal(a["mu"], b["mu"])
    np.testing.assert_array_equal(a["chi"], b["chi"])
    capsys.readouterr()
    assert main(["scene", "shear_band_seeded"]) == 0
    (tmp_path / "shipped.toml").write_text(capsys.readouterr().out)
    assert (dict(stzfield.load_scene(tmp_path / "shipped.toml"))
            == dict(stzfield.load_scene("shear_band_seeded")))


def test_tracker_interrupts_do_not_change_results(tmp_path):
    """The integrator steps across py-pde tracker interrupts: same steps, same output."""
    import pde

    seen = []
    tracker = pde.trackers.CallbackTracker(lambda state, t: seen.append(state[1].data[0]),
                                           interrupts=1e-4)
    scene = stzfield.make_scene({"loading": {"duration": 0.006}, "grid": {"n": 2}})
    a = read_output(stzfield.run(scene, tmp_path / "a.h5", progress=False))
    b = read_output(stzfield.run(scene, tmp_path / "b.h5", progress=False, trackers=[tracker]))
    assert len(seen) >= 50
    for k in ("t", "mu", "chi", "slip"):
        np.testing.assert_array_equal(a[k], b[k])
    assert a["attrs"]["solver_steps"] == b["attrs"]["solver_steps"]
    # the tracker saw the continuous extension: close to the stored μ at its times
    t_seen = np.arange(len(seen)) * 1e-4
    np.testing.assert_allclose(seen, np.interp(t_seen, a["t"], a["mu"]), atol=5e-3)


def test_any_exception_marks_the_file_failed(tmp_path, monkeypatch):
    """Not only solver errors: whatever stops a run, the file is not marked complete."""
    from interrupts import after_each_step

    def boom(k, integ):
        if k > 20:
            raise MemoryError("simulated")

    after_each_step(monkeypatch, boom)
    with pytest.raises(MemoryError):
        stzfield.run(stzfield.make_scene(), tmp_path / "m.h5", progress=False)
    d = read_output(tmp_path / "m.h5")
    assert d["attrs"]["status"] == "failed" and "MemoryError" in d["attrs"]["error"]


def test_a_py_pde_storage_tracker_records_the_run(tmp_path):
    """py-pde's trackers see the run: a MemoryStorage tracker stores χ(z) and μ at its
    times, equal to the output file's samples there, and py-pde plots it."""
    import pde

    storage = pde.MemoryStorage()
    scene = stzfield.make_scene({"grid": {"n": 4}, "loading": {"duration": 0.004}})
    d = read_output(stzfield.run(scene, tmp_path / "s.h5", progress=False,
                                 trackers=[storage.tracker(interrupts=1e-3)]))
    assert np.allclose(storage.times, [0, 1e-3, 2e-3, 3e-3, 4e-3])
    for t, state in storage.items():
        i = int(np.argmin(np.abs(d["t"] - t)))
        assert d["t"][i] == pytest.approx(t, abs=1e-15)
        np.testing.assert_allclose(state[0].data, d["chi"][i], rtol=1e-12)
        assert state[1].data[0] == pytest.approx(d["mu"][i], rel=1e-12)
    pde.plot_kymograph(storage, field_index=0, action="none")


def test_outputs_open_with_xarray_with_coordinates_and_units(tmp_path):
    """A finished and a killed output open with plain xarray (netCDF-4 layout: t and z are
    dimension scales) and read_output(as_xarray=True) gives the same."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import xarray as xr

    scene = stzfield.make_scene({"grid": {"n": 4}, "loading": {"duration": 0.004}})
    done = stzfield.run(scene, tmp_path / "done.h5", progress=False)
    (tmp_path / "long.toml").write_text(
        "[loading]\nv = 1.0\nh = 0.01\nduration = 0.3\n[initial]\nprofile = 'gaussian'\n"
        "amplitude = 0.002\ncenter = 0.005\nwidth = 5e-4\n[grid]\nn = 256\n"
        "[effects.diffusion]\nenabled = true\n")
    killed = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "-m", "stzfield", "run", "--quiet",
                             str(tmp_path / "long.toml"), "-o", str(killed)])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if stzfield.file_info(killed)["n_samples"] > 50:
                break
        except stzfield.OutputError:
            pass
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert read_output(killed)["attrs"]["status"] == "killed"  # (repairs it)
    for path, n in ((done, 4), (killed, 256)):
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            assert set(ds.coords) >= {"t", "z"} and ds.z.size == n
            assert ds.t.attrs["units"] == "s" and ds.z.attrs["units"] == "m"
            assert ds.chi.dims == ("t", "z") and ds.mu.attrs["units"] == "1"
            assert ds.slip_rate.attrs["units"] == "m/s" and "long_name" in ds.chi.attrs
            direct = read_output(path, as_xarray=True)
            np.testing.assert_array_equal(direct.chi.values, ds.chi.values)
            assert direct.attrs["status"] == ds.attrs["status"]


def test_resume_with_another_output_dt_keeps_the_new_regular_grid(tmp_path, monkeypatch):
    """output.dt may change on resume: the regular samples after the cut follow the new
    grid (the sampler's index is recomputed from the checkpoint time)."""
    from interrupts import sigterm_run

    scene = stzfield.make_scene({"loading": {"duration": 0.01}, "output": {"dt": 1e-5}})
    sigterm_run(monkeypatch, scene, tmp_path / "r.h5", lambda k, integ: k == 200)
    cut = stzfield.file_info(tmp_path / "r.h5")["t_reached"]
    stzfield.run(resume=tmp_path / "r.h5", progress=False, overrides=["output.dt=1e-3"])
    t = read_output(tmp_path / "r.h5")["t"]
    grid = np.arange(1, 11) * 1e-3
    for tk in grid[grid > cut * (1 + 1e-12)]:
        assert np.min(np.abs(t - tk)) <= 1e-15, tk


def test_a_second_ctrl_c_resumes_with_the_checkpoints_statistics(tmp_path, monkeypatch):
    """A KeyboardInterrupt (a second SIGINT) in mid-run falls back on the last checkpoint on
    disk; the file keeps that checkpoint's solver statistics, so the resumed run counts
    each step once: its steps and rejections are those of the run without interruption."""
    from interrupts import after_each_step

    scene = stzfield.load_scene("paper_fig3_p45", ["loading.duration=0.01"])
    ref = read_output(stzfield.run(scene, tmp_path / "ref.h5", progress=False))

    def second_sigint(k, integ):
        if k == 300:
            raise KeyboardInterrupt

    out = tmp_path / "i.h5"
    with monkeypatch.context() as mp:
        after_each_step(mp, second_sigint)
        with pytest.raises(stzfield.RunInterrupted, match="second SIGINT"):
            stzfield.run(scene, out, progress=False)
    d = read_output(out)
    assert d["attrs"]["status"] == "interrupted"
    assert d["attrs"]["solver_steps"] == stzfield.file_info(out)["checkpoint"].stats["steps"]
    stzfield.run(resume=out, progress=False)
    done = read_output(out)
    for key in ("t", "mu", "chi"):
        np.testing.assert_array_equal(done[key], ref[key], err_msg=key)
    for key in ("solver_steps", "solver_rejected"):
        assert done["attrs"][key] == ref["attrs"][key], key


def test_a_command_line_run_does_not_import_scipy_linalg(tmp_path):
    """The command line loads the one extension numba's BLAS probe imports
    (``_cache.load_cython_blas_alone``): numba still finds a BLAS, scipy.linalg's __init__ is
    not run, and importing scipy.linalg afterwards in the same process still works."""
    import subprocess
    import sys

    code = ("import atexit, sys\n"
            "sys.argv = ['stzfield', 'run', '--set', 'loading.duration=1e-3', '-o', sys.argv[1],"
            " '--quiet']\n"
            "def after():\n"  # the command ends the process: look at it in an exit handler
            "    import numba.np.arraymath as am\n"
            "    print('scipy.linalg' in sys.modules, am._HAVE_BLAS)\n"
            "    import numpy as np, scipy.linalg\n"
            "    print(scipy.linalg.solve(np.eye(2), np.ones(2)).tolist())\n"
            "atexit.register(after)\n"
            "import stzfield.cli as cli\n"
            "cli.console()\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "r.h5")],
                         capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[-3:] == ["False True", "[1.0, 1.0]", ""]


@pytest.mark.parametrize("kwargs, says", [
    ({"overwrite": "no"}, "overwrite = 'no': True or False"),
    ({"allow_large": 1}, "allow_large = 1: True or False"),
    ({"scene": "x.toml", "resume": "y.h5"}, "give no scene, out or overwrite"),
    ({"out": "o.h5", "resume": "y.h5"}, "give no scene, out or overwrite"),
])
def test_run_refuses_flags_that_are_not_bools_and_resume_with_a_target(tmp_path, monkeypatch,
                                                                        kwargs, says):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(stzfield.SceneError, match=re.escape(says)):
        stzfield.run(**kwargs)
    assert list(tmp_path.iterdir()) == []


def test_overrides_as_none_dict_or_pair_and_a_wrong_type_refused():
    assert stzfield.load_scene(None, None)["loading.v"] == stzfield.load_scene(None)["loading.v"]
    assert stzfield.load_scene(None, {"loading.v": 0.5})["loading.v"] == 0.5
    assert stzfield.load_scene(None, ("loading.v", 0.7))["loading.v"] == 0.7
    assert stzfield.load_scene(None, ("loading.v=0.2", "grid.n=8"))["grid.n"] == 8
    with pytest.raises(stzfield.SceneError, match="overrides = 5"):
        stzfield.load_scene(None, 5)


def test_a_set_key_given_twice_is_refused(tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "stzfield", "run", "--set", "loading.v=1",
                        "--set", "loading.v = 2", "-o", str(tmp_path / "x.h5")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "given twice" in p.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_run_stops_resumably_once_its_file_passes_the_size_limit(tmp_path, monkeypatch):
    """The 2 GB limit (here 100 kB) also holds while a run writes, where event sampling can
    outgrow the estimate: interrupted (exit 124) at the first flush past it, the file
    truthful, and a resume with allow_large=True ends as the run uninterrupted does."""
    from stzfield import output, runner

    scene = stzfield.load_scene("shear_band_seeded", ["grid.n=64", "loading.duration=0.006"])
    whole = read_output(stzfield.run(scene, tmp_path / "whole.h5", progress=False))
    monkeypatch.setattr(runner, "RUN_SIZE_LIMIT", 100e3)
    monkeypatch.setattr(output.OutputWriter, "flush_due", lambda self: self.nblock >= 200)
    with pytest.raises(stzfield.RunInterrupted, match="output size limit") as err:
        stzfield.run(scene, tmp_path / "cut.h5", progress=False)
    assert err.value.exit_code == 124
    info = stzfield.file_info(tmp_path / "cut.h5")
    assert info["status"] == "interrupted" and 0 < info["t_reached"] < 0.006
    assert (tmp_path / "cut.h5").stat().st_size > 100e3
    monkeypatch.undo()
    stzfield.run(resume=tmp_path / "cut.h5", progress=False, allow_large=True)
    done = read_output(tmp_path / "cut.h5")
    assert done["attrs"]["status"] == "complete"
    for name in ("t", "mu", "chi", "slip_rate"):
        assert np.array_equal(done[name], whole[name], equal_nan=True), name


@pytest.mark.parametrize("bad, says", [("", "a TOML file's path"), (b"x.toml", "a TOML file's path"),
                                       (5, "a TOML file's path"),
                                       ("paper_fig99", "nor a shipped scene")])
def test_load_scene_names_what_a_scene_can_be(bad, says):
    with pytest.raises(stzfield.SceneError, match=re.escape(says)):
        stzfield.load_scene(bad)


def test_a_symlink_loop_as_output_is_refused_and_left_alone(tmp_path):
    import os

    (tmp_path / "a.h5").symlink_to("b.h5")
    (tmp_path / "b.h5").symlink_to("a.h5")
    with pytest.raises(stzfield.OutputError, match="symlink loop"):
        stzfield.run(stzfield.load_scene(None, ["loading.duration=1e-3"]), tmp_path / "a.h5",
                     progress=False)
    assert os.readlink(tmp_path / "a.h5") == "b.h5" and os.readlink(tmp_path / "b.h5") == "a.h5"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5", "b.h5"]


@pytest.mark.parametrize("how", ["-o", "--set"])
@pytest.mark.parametrize("name, says", [("x.h5/", "'/'"), ("a\nb.h5", "control character"),
                                        ("a\x85b.h5", "control character")])
def test_an_output_name_ending_in_a_slash_or_with_a_newline_is_refused(tmp_path, how, name, says):
    import subprocess
    import sys

    arg = ["-o", name] if how == "-o" else ["--set", f"output.path={json.dumps(name)}"]
    p = subprocess.run([sys.executable, "-m", "stzfield", "run", "--set", "loading.duration=1e-3",
                        *arg], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and says in p.stderr, p.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_run_whose_pace_would_take_too_long_says_so_once(tmp_path, monkeypatch, capsys):
    """The progress bar's one-line notice of a run that would need longer than SLOW_LEFT at
    its pace after SLOW_AFTER seconds (here both 0: every run is slow); no notice when quiet."""
    from stzfield import runner

    monkeypatch.setattr(runner._Progress, "SLOW_AFTER", 0.0)
    monkeypatch.setattr(runner._Progress, "SLOW_LEFT", 0.0)
    scene = stzfield.load_scene(None, ["loading.duration=2e-3"])
    stzfield.run(scene, tmp_path / "a.h5", progress=True)
    assert capsys.readouterr().err.count("at its pace of the last") == 1
    stzfield.run(scene, tmp_path / "b.h5", progress=False)
    assert "at its pace of the last" not in capsys.readouterr().err


_ENDING = """
import os, sys
real_exit = os._exit
def exit_now(code):
    print("os._exit", code, flush=True)
    real_exit(code)
os._exit = exit_now
out, other = sys.argv[1:]
sys.argv = ["stzfield", "run", "--set", "loading.duration=1e-3", "-o", out, "--quiet"]
import stzfield.cli as cli
run = cli.main
kept = []
def main():  # the command, then what it leaves behind
    code = run()
    leave()
    return code
def leave():
{leave}
cli.main = main
cli.console()
"""


@pytest.mark.parametrize("leave, quick, left", [
    ("pass", True, None),
    ("import atexit\natexit.register(lambda: open(other, 'w').write('handler ran'))",
     True, "handler ran"),
    ("f = open(other, 'w')\nf.write('still buffered')\nkept.append(f)", False,
     "still buffered"),
    ("import h5py\nf = h5py.File(other, 'w')\nf['x'] = [1.5, 2.5]\nkept.append(f)", False,
     [1.5, 2.5]),
    ("import threading, time\ndef late():\n    time.sleep(0.3)\n"
     "    open(other, 'w').write('thread done')\nthreading.Thread(target=late).start()", False,
     "thread done"),
    ("import h5py\nf = h5py.File(other, 'w')\n"
     "ds = f.create_dataset('x', data=[1.5, 2.5], maxshape=(None,))\ndel f\n"
     "ds.resize((3,))\nds[2] = 3.5\nkept.append(ds)", False, [1.5, 2.5, 3.5]),
    ("sys.setprofile(lambda *a: None)", False, None),
    ("sys.argv[0] = 'kernel_launcher.py'", False, None),
    ("import h5py, numpy as np\nf = h5py.File(other, 'w')\nf['x'] = [1.5]\n"
     "f['t'] = np.dtype('f8')\nt = f['t']\ndel f\nt.attrs['late'] = 2.5\nkept.append(t)",
     False, [1.5]),
    ("import atexit\nkept.append(open(other + '.open', 'w'))\n"
     "atexit.register(lambda: open(other, 'w').write('handler ran'))", False, "handler ran"),
    ("import atexit\natexit.register(lambda: kept.append(open(other, 'w')) or "
     "kept[-1].write('left by a handler'))", False, "left by a handler"),
    ("import ctypes\nlibc = ctypes.CDLL(None)\nlibc.fopen.restype = ctypes.c_void_p\n"
     "fp = libc.fopen(other.encode(), b'w')\n"
     "libc.fputs(b'C stdio', ctypes.c_void_p(fp))", False, "C stdio"),
], ids=["plain", "exit-handler", "open-file", "open-hdf5", "thread", "hdf5-dataset-only",
        "profiler", "another-program", "hdf5-committed-type-only", "exit-handler-plain-exit",
        "file-left-by-an-exit-handler", "c-library-file"])
def test_the_command_skips_the_teardown_only_when_nothing_is_left_open(tmp_path, leave,
                                                                       quick, left):
    """``cli.console`` ends with ``os._exit`` after the exit handlers (the interpreter's
    teardown costs about 0.1-0.45 s with numba loaded) only in the command's own process,
    when the command left no file open for writing (Python's, HDF5's or a C library's, also
    after the exit handlers), no other thread runs and no profiler waits; otherwise the
    plain exit flushes and closes what is open (or raises SystemExit to its caller)."""
    import subprocess
    import sys

    import h5py

    out, other = tmp_path / "r.h5", tmp_path / "other"
    code = _ENDING.format(leave="\n".join("    " + line for line in leave.split("\n")))
    done = subprocess.run([sys.executable, "-c", code, str(out), str(other)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert ("os._exit 0" in done.stdout) == quick
    if not quick and left is not None:  # the same with stdin closed: a file left open takes
        other.unlink()  # descriptor 0, which must count too
        out.unlink()
        done = subprocess.run(["sh", "-c", 'exec "$0" "$@" <&-', sys.executable, "-c", code,
                               str(out), str(other)], capture_output=True, text=True)
        assert done.returncode == 0 and "os._exit 0" not in done.stdout, done.stderr
        assert other.exists()
    assert read_output(out)["attrs"]["status"] == "complete"
    if isinstance(left, str):
        assert other.read_text() == left
    elif left is not None:
        with h5py.File(other, "r") as f:
            assert f["x"][()].tolist() == left
            assert "t" not in f or f["t"].attrs["late"] == 2.5


def test_the_exit_check_never_raises(monkeypatch):
    """With no argv at all (a program that calls console() itself) the check says 'plain
    exit' instead of failing after the work is done."""
    from stzfield import cli

    monkeypatch.setattr(sys, "argv", [])
    assert cli._nothing_left_open(cli._written_descriptors()) is False


@pytest.mark.parametrize("how", ["-o", "--set"])
def test_one_rule_for_output_names_given_either_way(tmp_path, how):
    """``-o`` and ``output.path`` take the same names (``files.name_fault``): a name with a
    no-break space, which Python does not call printable, is a file name like any other."""
    import subprocess
    import sys

    name = "n\u00a0b.h5"
    arg = ["-o", name] if how == "-o" else ["--set", f'output.path="{name}"']
    p = subprocess.run([sys.executable, "-m", "stzfield", "run", "--set", "loading.duration=1e-3",
                        "--quiet", *arg], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert read_output(tmp_path / name)["attrs"]["status"] == "complete"


def test_a_command_whose_output_cannot_be_written_still_fails(tmp_path):
    """Output that only the last flush writes, onto a full device: exit status 120 and
    Python's message, as before the command left with os._exit; and a profiler given the
    whole command still writes its file."""
    import os
    import subprocess
    import sys

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    with open("/dev/full", "w") as full:  # prints one line: the file's name
        p = subprocess.run([sys.executable, "-m", "stzfield", "run", "--set",
                            "loading.duration=1e-3", "-o", str(tmp_path / "f.h5"), "--quiet"],
                           stdout=full, stderr=subprocess.PIPE, text=True,
                           env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})
    assert p.returncode == 120 and "No space left on device" in p.stderr, p.stderr
    subprocess.run([sys.executable, "-m", "cProfile", "-o", str(tmp_path / "prof"), "-m",
                    "stzfield", "run", "--set", "loading.duration=1e-3", "-o",
                    str(tmp_path / "r.h5"), "--quiet"], check=True, capture_output=True)
    assert (tmp_path / "prof").stat().st_size > 0


@pytest.mark.parametrize("how", ["-o", "--set"])
def test_an_output_name_that_is_not_utf8_is_refused(tmp_path, how):
    """A name holding a byte that is no UTF-8 character (the file records its scene as text)
    is refused in one line before any compute, given either way."""
    import subprocess

    name = os.fsdecode(b"\xff.h5")
    arg = ["-o", name] if how == "-o" else ["--set", f"output.path={name}"]
    p = subprocess.run([sys.executable, "-m", "stzfield", "run", "--set", "loading.duration=1e-3",
                        "--quiet", *arg], capture_output=True, cwd=tmp_path)
    assert p.returncode == 2 and b"traceback" not in p.stderr.lower(), p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []


def test_the_command_starts_without_the_cyclic_collector_for_a_while(monkeypatch):
    """``cli._quiet_collector``: in the command's own process the collector is off at once,
    on again after GC_AFTER seconds, and on in a forked child; another program's process
    keeps it on."""
    import gc
    import time

    from stzfield import cli

    monkeypatch.setattr(cli, "GC_AFTER", 0.2)
    assert gc.isenabled()
    monkeypatch.setattr(sys, "argv", ["kernel_launcher.py"])  # another program's process
    cli._quiet_collector()
    assert gc.isenabled()
    monkeypatch.setattr(sys, "argv", ["stzfield", "run"])
    try:
        cli._quiet_collector()
        assert not gc.isenabled()
        pid = os.fork()
        if pid == 0:
            os._exit(0 if gc.isenabled() else 1)
        assert os.waitpid(pid, 0)[1] == 0
        deadline = time.monotonic() + 10
        while not gc.isenabled() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert gc.isenabled()
    finally:
        gc.enable()
