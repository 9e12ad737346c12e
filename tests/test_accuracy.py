"""Per-run error estimates (stzfield.accuracy): validated against fine references on three
kinds of scene, the target loop, the sweep's error columns, located slip-rate peaks."""

import json
from pathlib import Path

import numpy as np
import pytest

import stzfield
from stzfield import accuracy
from stzfield.sweep import read_summary, sweep

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
KINDS = {  # scene, overrides, reference refinement of N
    "homogeneous": ("paper_fig4_unvibrated.toml", ["loading.duration=0.012"], 1),
    "band": ("shear_band_seeded.toml", ["grid.n=64"], 4),
    "depth_vibration": ("vibration_bottom_L0.2mm.toml", ["grid.n=32", "loading.duration=0.008"], 4),
    "band_refined_grid": ("shear_band_h1mm.toml", ["grid.n=32", "loading.duration=0.012"], 4),
}


@pytest.mark.parametrize("kind", KINDS)
def test_estimates_bracket_the_true_error(tmp_path, kind):
    """For every event measure, the estimate from companion runs against the error against a
    reference on 4N cells at rtol 1e-10: at least 90 % are upper bounds, none falls below
    0.4 of the true error (a difference that happens to cancel between the runs: seen on a
    band's event duration, at 0.43–0.52 as round-off moves the run), and the median
    overestimates by less than 4."""
    name, sets, refine = KINDS[kind]
    scene = stzfield.load_scene(SCENARIOS / name, sets)
    path = stzfield.run(scene, tmp_path / "main.h5", progress=False)
    result = accuracy.estimate(path)
    assert accuracy.read_estimate(stzfield.read_output(path))["rows"] == result["rows"]
    ref = stzfield.read_output(stzfield.run(scene, tmp_path / "ref.h5", progress=False, overrides=[
        f"grid.n={scene['grid.n'] * refine}", "solver.rtol=1e-10", "solver.atol=1e-13"]))
    true = accuracy._differences(stzfield.read_output(path), ref)
    ratios = [r["estimate"] / true[r["quantity"]] for r in result["rows"]
              if r["quantity"].startswith("event ") and r["quantity"] in true
              and true[r["quantity"]] > 1e-10 * max(abs(r["value"]), 1e-30)]
    assert len(ratios) >= 14  # an error below 1e-10 is round-off (the centre of a symmetric band)
    ratios = np.array(ratios)
    assert np.mean(ratios >= 1) >= 0.9 and ratios.min() >= 0.4, np.sort(ratios)[:5]
    assert np.median(ratios) < 4


def test_target_tightens_until_met_and_says_when_it_cannot(tmp_path, capsys):
    from stzfield.cli import main

    out = tmp_path / "t.h5"
    homogeneous = str(SCENARIOS / "paper_fig4_unvibrated.toml")
    assert main(["run", "--quiet", homogeneous, "-o", str(out), "--set", "loading.duration=0.01",
                 "--set", "solver.rtol=1e-6", "--set", "solver.atol=1e-9",
                 "--set", "accuracy.target=1e-4"]) == 0
    d = stzfield.read_output(out)
    w = accuracy.worst(accuracy.read_estimate(d))
    assert w["relative"] <= 1e-4
    assert stzfield.output.stored_scene(out, d["attrs"]["scene"])["solver.rtol"] < 1e-6  # tightened
    capsys.readouterr()
    out2 = tmp_path / "u.h5"
    assert main(["run", "--quiet", homogeneous, "-o", str(out2), "--set", "accuracy.target=1e-9",
                 "--set", "loading.duration=0.01", "--set", "accuracy.max_refinements=0"]) == 5
    err = capsys.readouterr().err
    assert "above accuracy.target" in err and err.count("\n") == 1
    assert stzfield.read_output(out2)["attrs"]["status"] == "complete"  # the run is kept


def test_sweep_summaries_get_error_columns(tmp_path):
    scene = stzfield.make_scene({"loading": {"duration": 0.006}, "grid": {"n": 2},
                                 "accuracy": {"estimate": True}}, name="e")
    rows = read_summary(sweep(scene, {"initial.chi": [0.18, 0.2]}, tmp_path, n_workers=1,
                              progress=False))
    for r in rows:
        assert r["status"] == "complete"
        assert 0 < r["first_event_time_error"] < 1e-3 * r["first_event_time"]
        assert np.isfinite(r["peak_slip_rate_error"])


def test_a_sweep_whose_cases_miss_their_target_says_so_and_exits_5(tmp_path, capsys):
    """Cases complete but above their accuracy.target: the summary is written (status
    complete, the error column says the target is not met) and the sweep raises
    AccuracyError (exit 5, like a single run), also when it runs again and reuses them;
    ``allow_failures`` accepts them."""
    from stzfield.cli import main
    from stzfield.errors import AccuracyError

    scene = stzfield.make_scene({"loading": {"duration": 0.006}, "grid": {"n": 1},
                                 "accuracy": {"target": 1e-14, "max_refinements": 0}}, name="e")
    vary = {"initial.chi": [0.18, 0.2]}
    with pytest.raises(AccuracyError, match="2 of 2 cases .* accuracy.target") as err:
        sweep(scene, vary, tmp_path, n_workers=1, progress=False)
    rows = read_summary(err.value.summary)
    assert [r["status"] for r in rows] == ["complete"] * 2
    assert all("accuracy.target is not met" in r["error"] for r in rows)
    again = read_summary(sweep(scene, vary, tmp_path, n_workers=1, progress=False,
                               allow_failures=True))  # reused cases still say so
    assert all(r["skipped"] and "accuracy.target is not met" in r["error"] for r in again)
    first = Path(rows[0]["path"])
    first.write_text("not hdf5")  # one case now fails: exit 4, naming both kinds
    with pytest.raises(stzfield.errors.SweepError, match="1 of 2 cases did not complete.*"
                       "above their accuracy.target: e__chi=0.2"):
        sweep(scene, vary, tmp_path, n_workers=1, progress=False)
    first.unlink()
    (tmp_path / "e.toml").write_text("[loading]\nduration = 0.006\n[grid]\nn = 1\n"
                                      "[accuracy]\ntarget = 1e-14\nmax_refinements = 0\n")
    capsys.readouterr()
    assert main(["sweep", str(tmp_path / "e.toml"), "--vary", "initial.chi=0.18,0.2", "-o",
                 str(tmp_path), "--workers", "1", "--quiet"]) == 5
    out, err = capsys.readouterr()
    assert "complete" in out and err.count("\n") == 1 and "accuracy.target" in err


def test_the_slip_rate_peak_is_located_between_steps(tmp_path):
    """The stored peak slip rate of an event equals the peak of a run sampled far more
    densely: the sampler finds it on the continuous extension."""
    scene = stzfield.load_scene(SCENARIOS / "paper_fig4_unvibrated.toml", ["loading.duration=0.006"])
    d = stzfield.read_output(stzfield.run(scene, tmp_path / "a.h5", progress=False))
    dense = stzfield.read_output(stzfield.run(scene, tmp_path / "b.h5", progress=False,
                                              overrides=["output.dlog_rate=0.001", "output.dmu=1e-4"]))
    assert d["slip_rate"].max() == pytest.approx(dense["slip_rate"].max(), rel=1e-6)


def test_the_accuracy_stage_keeps_to_the_wall_limit_and_the_complete_run(tmp_path):
    """A target too tight to meet, under a wall-time limit: the run stops resumably within
    the limit, the file stays the last complete run with its estimate, says that the target
    is not met, and ``stzfield estimate`` (after_run) goes on from there."""
    import time

    from stzfield.errors import RunInterrupted
    from stzfield.output import describe, file_info

    scene = stzfield.load_scene(SCENARIOS / "shear_band_seeded.toml", [
        "grid.n=32", "loading.duration=0.006", "accuracy.target=1e-9"])
    path = tmp_path / "a.h5"
    t0 = time.monotonic()
    with pytest.raises(RunInterrupted) as err:
        stzfield.run(scene, path, progress=False, wall_limit=2.0)
    assert time.monotonic() - t0 < 2.0 + 1.5 and err.value.exit_code == 124
    assert "stzfield estimate" in str(err.value)
    info = file_info(path)
    assert info["status"] == "complete" and info["attrs"]["accuracy_state"] == "interrupted"
    assert "NOT met" in describe(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]  # no trial file left
    history = json.loads(info["attrs"]["accuracy_history"])
    stored = stzfield.output.stored_scene(path, info["scene"])
    assert (history[-1]["n"], history[-1]["rtol"]) == (stored["grid.n"], stored["solver.rtol"])
    rows = accuracy.read_estimate(stzfield.read_output(path))["rows"]
    (tmp_path / ".a.h5.companions").mkdir()  # as a killed estimate leaves it
    (tmp_path / ".a.h5.companions" / "tight.h5").write_bytes(b"x")
    with pytest.raises(RunInterrupted):
        accuracy.after_run(path, wall_limit=0.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]
    assert accuracy.read_estimate(stzfield.read_output(path))["rows"] == rows
    assert file_info(path)["status"] == "complete"


def test_an_estimate_holds_the_writer_lock_and_checks_tables(tmp_path):
    from stzfield.errors import OutputError
    from stzfield.lock import WriterLock

    (tmp_path / "t.txt").write_text("0 0.18\n0.005 0.182\n0.01 0.18\n")
    scene = stzfield.load_scene(SCENARIOS / "shear_band_seeded.toml", [
        "grid.n=16", "loading.duration=0.002", "initial.profile=table",
        f"initial.table={tmp_path / 't.txt'}"])
    path = stzfield.run(scene, tmp_path / "b.h5", progress=False)
    before = path.read_bytes()
    import threading

    held, done = threading.Event(), threading.Event()

    def hold():  # another writer (a thread's lock is not this thread's to re-enter)
        with WriterLock(path):
            held.set()
            done.wait(30)

    other = threading.Thread(target=hold)
    other.start()
    held.wait(30)
    try:
        with pytest.raises(OutputError, match="being written"):
            accuracy.estimate(path)
    finally:
        done.set()
        other.join()
    (tmp_path / "t.txt").write_text("0 0.18\n0.005 0.25\n0.01 0.18\n")
    with pytest.raises(OutputError, match="changed since the run was made"):
        accuracy.estimate(path)
    assert path.read_bytes() == before
    with __import__("h5py").File(path, "r+") as f:
        f.attrs["status"] = "interrupted"
    with pytest.raises(OutputError, match="need a complete run"):
        accuracy.estimate(path)


def test_a_sweep_reuses_cases_that_refined_towards_their_target(tmp_path):
    """A case whose accuracy.target made it tighten its tolerance is the same case when the
    sweep runs again: reused, not refused as another run nor recomputed."""
    scene = stzfield.make_scene({"loading": {"duration": 0.006}, "grid": {"n": 1},
                                 "accuracy": {"target": 1e-5}}, name="e")
    for reused in (False, True):
        rows = read_summary(sweep(scene, {"initial.chi": [0.18, 0.2]}, tmp_path, n_workers=1,
                                  progress=False))
        assert [(r["status"], r["skipped"]) for r in rows] == [("complete", reused)] * 2
    d = stzfield.read_output(rows[0]["path"])
    assert stzfield.output.stored_scene(rows[0]["path"], d["attrs"]["scene"])["solver.rtol"] < \
        scene["solver.rtol"]  # it did refine


def test_a_refinement_holds_the_file_and_a_kill_leaves_it_truthful(tmp_path):
    """While the accuracy stage refines, the file's lock is held (a --force run of it is
    refused); a SIGKILL then leaves the last complete run marked 'interrupted' (info: NOT
    met), which sweeps treat as unfinished and ``stzfield estimate`` finishes, within
    accuracy.max_refinements in all and under the scene's own name."""
    import signal
    import subprocess
    import sys
    import time

    from stzfield.output import describe, file_info
    from stzfield.runner import existing_run

    out = tmp_path / "r.h5"
    argv = [sys.executable, "-m", "stzfield", "run", "paper_fig4_unvibrated", "-o", str(out),
            "--quiet", "--set", "loading.duration=0.1", "--set", "accuracy.target=1e-9",
            "--set", "accuracy.max_refinements=3"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    trial = tmp_path / ".r.refining.h5"
    deadline = time.monotonic() + 120
    while not trial.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert trial.exists(), proc.stderr.read()
    proc.send_signal(signal.SIGSTOP)  # frozen while it refines (its runs take a second or less)
    force = subprocess.run(argv[:4] + ["-o", str(out), "--force", "--quiet", "--set",
                                       "loading.duration=0.003"], capture_output=True, text=True)
    assert force.returncode == 2 and "being written" in force.stderr
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    info = file_info(out)
    assert info["status"] == "complete" and info["attrs"]["accuracy_state"] == "interrupted"
    assert "NOT met" in describe(out)
    scene = stzfield.load_scene("paper_fig4_unvibrated", ["loading.duration=0.1",
                                                          "accuracy.target=1e-9",
                                                          "accuracy.max_refinements=3"])
    assert existing_run(out, scene)[0] == "estimate"
    with pytest.raises(stzfield.errors.AccuracyError):
        accuracy.after_run(out)
    info = file_info(out)
    history = json.loads(info["attrs"]["accuracy_history"])
    assert len(history) == 4 and info["attrs"]["accuracy_state"] == "unmet"  # 3 refinements
    assert info["scene_name"] == "paper_fig4_unvibrated"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]
    with pytest.raises(stzfield.errors.AccuracyError):  # continued again: nothing more to do
        accuracy.after_run(out)
    assert len(json.loads(file_info(out)["attrs"]["accuracy_history"])) == 4
    assert existing_run(out, scene)[0] == "reuse"
