"""Bad input and hostile actions, replayed through the command line: each gives one clear
line, the documented exit status, no traceback, and changes no file it should not.

The classes here are the rows of the README table "Bad input and faults"; interrupts are
in test_signals.py, property-based fuzzing in test_fuzz.py.
"""

import hashlib
import os
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import stzfield
from stzfield.cli import main
from stzfield.output import profile_rows

SMALL = "[loading]\nduration = 0.002\n[grid]\nn = 2\n"


def tree(root):
    """{relative path: sha256} of every file under root."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.fixture
def cli(tmp_path, monkeypatch, capsys):
    """cli(*argv) -> (exit status, stderr) run in tmp_path; stderr must be one line."""
    monkeypatch.chdir(tmp_path)

    def call(*argv, lines=1):
        capsys.readouterr()
        rc = main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert "Traceback" not in err
        if rc != 0:
            assert err.strip().count("\n") == lines - 1, err
            assert err.startswith("stzfield"), err
        return rc, err
    return call


@pytest.fixture
def files(tmp_path):
    """Output files of every kind, made once per test in tmp_path/f."""
    d = tmp_path / "f"
    d.mkdir()
    (d / "s.toml").write_text(SMALL)
    stzfield.run(d / "s.toml", d / "complete.h5", progress=False)
    (d / "empty.h5").write_bytes(b"")
    (d / "text.h5").write_text("t,mu\n0,0.1\n")
    with h5py.File(d / "foreign.h5", "w") as f:
        f["x"] = np.arange(3)
    data = (d / "complete.h5").read_bytes()
    (d / "truncated.h5").write_bytes(data[: len(data) // 2])
    noisy = bytearray(data)
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(noisy), 2000):
        noisy[i] = rng.integers(0, 256)
    (d / "garbage.h5").write_bytes(bytes(noisy))
    (d / "adir.h5").mkdir()
    return d


DAMAGED = ["missing.h5", "empty.h5", "text.h5", "foreign.h5", "truncated.h5", "adir.h5"]
WORDS = {"missing.h5": "no such file", "empty.h5": "empty", "text.h5": "not an HDF5 file",
         "foreign.h5": "not a stzfield output file", "truncated.h5": "damaged",
         "adir.h5": "directory"}


# ---------------------------------------------------------------------------------
# scene input
# ---------------------------------------------------------------------------------

BAD_SETS = [
    (["loading.v=1" + "0" * 400], "loading.v"),
    (["initial.mu=1e300"], "from -10 to 10"),
    (["effects.vibration.rho=1e-3"], "effects.vibration.enabled = true"),
    (["effects.diffusion.length=1e-4"], "effects.diffusion.enabled = true"),
    (["initial.width=1e-4"], "initial.profile = 'gaussian'"),
    (["solver.atol=1"], "solver.atol"),
    (["solver.rtol=0.5"], "solver.rtol"),
    (["output.dt=1e-12"], "would write about"),
    (["grid.n=1000000"], "would write about"),
    (["initial.profile='noise'", "initial.amplitude=0.01", "initial.correlation_length=1e-11"],
     "initial.correlation_length"),
    (["initial.profile='noise'", "initial.amplitude=0.01", "initial.correlation_length=1e-9",
      "loading.h=1", "grid.n=8"], "modes"),
    (["initial.profile='gaussian'", "initial.amplitude=0.01", "initial.center=0.002"],
     "must lie in the layer"),
    (["initial.profile='gaussian'", "initial.amplitude=0.01", "initial.width=1e-9", "grid.n=8"],
     "between cell centres"),
    # profiles the grid cannot show: before, run as a uniform layer (or an aliased mode)
    (["initial.profile='cosine'", "initial.amplitude=0.01", "initial.mode=15", "grid.n=8"],
     "'initial.mode' = 15: on grid.n = 8 cells a cosine of mode 15 is aliased"),
    (["initial.profile='cosine'", "initial.amplitude=0.01", "initial.mode=8", "grid.n=8"],
     "mode 8 is lost"),
    (["initial.profile='step'", "initial.amplitude=0.01", "initial.center=0.001", "grid.n=8"],
     "'initial.center' = 0.001 m: the step leaves every cell centre"),
    (["initial.profile='step'", "initial.amplitude=0.01", "initial.center=0", "grid.n=8"],
     "on one side"),
    (["initial.profile='gaussian'", "initial.amplitude=0.05", "initial.width=1e-4"],
     "'initial.profile' = 'gaussian' on grid.n = 1"),
    (["effects.vibration.enabled=true", "effects.vibration.rho=1e-3",
      "effects.vibration.schedule='windows'", "effects.vibration.windows=[[0.5, 0.6]]"],
     "after loading.duration"),
    (["output.dt=1"], "output.dt"),
    # the error estimate's companion runs at rtol/10, atol/10: before, refused after the run
    (["solver.atol=1e-20", "accuracy.estimate=true"], "it needs solver.atol >= 1e-19"),
    (["solver.rtol=1e-13", "accuracy.target=1e-3"], "it needs solver.rtol >= 1e-12"),
    (["grid.n"], "expected section.key=value"),
    (["grid.m=3"], "unknown scene key 'grid.m'"),
    (["loading.p=-3"], "loading.p"),
]


@pytest.mark.parametrize("sets,words", BAD_SETS, ids=[s[0][0][:30] for s in BAD_SETS])
def test_bad_scene_values(cli, tmp_path, sets, words):
    """On a homogeneous 1 mm scene without diffusion (a shipped scene, run by its name)."""
    argv = ["run", "--quiet", "paper_fig4_unvibrated"] + [x for s in sets for x in ("--set", s)]
    rc, err = cli(*argv)
    assert rc == 2 and words in err
    assert tree(tmp_path) == {}


def test_a_companion_run_too_large_is_refused_before_the_run(cli, tmp_path):
    """The error estimate's companion on 2N cells would write 2.9 GB where the run itself
    writes 1.5: refused before any compute, naming the companion (before: after the whole
    run, as 'this run would write', even with --allow-large)."""
    rc, err = cli("run", "--quiet", "shear_band_seeded", "-o", str(tmp_path / "big.h5"),
                  "--set", "grid.n=64", "--set", "loading.duration=0.001", "--set",
                  "output.dmu=8e-7", "--set", "accuracy.estimate=true")
    assert rc == 2 and "accuracy.estimate: its companion run at solver.rtol = 1e-07, grid.n = 128 " \
        "would write about 2.9 GB" in err
    assert tree(tmp_path) == {}


def test_a_wall_limit_taken_by_the_set_up_says_so(tmp_path):
    """--wall-limit counts the whole call; where the set-up (kernel loading) takes it, the
    interruption says how much it took (before: 'wall-time limit' after one step, with a
    solver time far below the limit and no word why)."""
    from stzfield.errors import RunInterrupted

    with pytest.raises(RunInterrupted, match=r"wall-time limit of 0\.001 s \(the set-up before "
                                             r"the first step, .* took [0-9.e-]+ s of it\)"):
        stzfield.run("paper_fig4_unvibrated", tmp_path / "w.h5", progress=False,
                     wall_limit=1e-3)
    assert stzfield.read_output(tmp_path / "w.h5")["attrs"]["status"] == "interrupted"


def test_the_resume_hint_is_given_only_for_the_scene_the_file_holds(cli, tmp_path):
    """An interrupted file of one scene, asked for by a run of another: refused, and told
    that --resume would continue the other scene (before: 'or --resume FILE to continue it')."""
    from stzfield.errors import RunInterrupted

    f = tmp_path / "a.h5"
    with pytest.raises(RunInterrupted):
        stzfield.run("paper_fig4_unvibrated", f, progress=False, wall_limit=1e-3)
    rc, err = cli("run", "--quiet", "paper_fig4_vibrated", "-o", str(f))
    assert rc == 2 and "holds another scene" in err and "--resume" in err
    rc, err = cli("run", "--quiet", "paper_fig4_unvibrated", "-o", str(f))
    assert rc == 2 and f"or --resume {f} to continue it" in err
    rc, err = cli("run", "--quiet", "paper_fig4_unvibrated", "-o", str(f), "--set",
                  "solver.rtol=1e-6")  # a key a resume may change: the hint carries it
    assert rc == 2 and f"or --resume {f} --set solver.rtol=1e-06 to continue it" in err


def test_bad_scene_files(cli, tmp_path):
    (tmp_path / "latin1.toml").write_bytes("[loading]\n# d\xe9j\xe0\nv = 1\n".encode("latin-1"))
    (tmp_path / "bad.toml").write_text("[loading\nv = 1")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 5000 + "]" * 5000)
    (tmp_path / "adir.toml").mkdir()
    before = tree(tmp_path)
    for name, words in [("latin1.toml", "not UTF-8"), ("bad.toml", "not valid TOML"),
                        ("deep.toml", "scene"), ("adir.toml", "directory"),
                        ("missing.toml", "cannot read")]:
        rc, err = cli("run", name)
        assert rc == 2 and words in err, (name, err)
    assert tree(tmp_path) == before


def test_tables_outside_the_layer_are_refused_with_a_units_hint(cli, tmp_path):
    (tmp_path / "mm.txt").write_text("0 0.18\n0.5 0.2\n1.0 0.18\n")  # z in mm
    (tmp_path / "half.txt").write_text("0 0.18\n0.0005 0.2\n")  # covers half the layer
    for table, words in [("mm.txt", "in mm"), ("half.txt", "must cover the cell centres")]:
        (tmp_path / "s.toml").write_text(
            f"[initial]\nprofile = 'table'\ntable = '{table}'\n[grid]\nn = 8\n")
        before = tree(tmp_path)
        rc, err = cli("run", "s.toml")
        assert rc == 2 and words in err and "initial.table" in err
        assert tree(tmp_path) == before


# ---------------------------------------------------------------------------------
# output targets: nothing is overwritten by accident
# ---------------------------------------------------------------------------------

def test_existing_outputs_are_kept(cli, tmp_path, files):
    (tmp_path / "s.toml").write_text(SMALL)
    before = tree(tmp_path)
    rc, err = cli("run", "s.toml", "-o", files / "complete.h5")
    assert rc == 2 and "exists (complete" in err and "--force" in err
    for name in ("text.h5", "foreign.h5", "truncated.h5", "empty.h5"):
        rc, err = cli("run", "s.toml", "-o", files / name, "--force")
        assert rc == 2 and "refusing to overwrite it even with --force" in err, err
    rc, err = cli("run", "s.toml", "-o", "s.toml")
    assert rc == 2 and ".h5 or .hdf5" in err
    rc, err = cli("run", "s.toml", "-o", files / "adir.h5")
    assert rc == 2 and "directory" in err
    rc, err = cli("run", "s.toml", "-o", tmp_path / "s.toml" / "x.h5")
    assert rc == 2 and "cannot create the folder" in err
    assert tree(tmp_path) == before


def test_force_replaces_only_a_stzfield_file(cli, tmp_path, files):
    (tmp_path / "s.toml").write_text(SMALL.replace("n = 2", "n = 3"))
    rc, _ = cli("run", "--quiet", "s.toml", "-o", files / "complete.h5", "--force")
    assert rc == 0 and stzfield.read_output(files / "complete.h5")["chi"].shape[1] == 3


def test_paths_in_a_scene_are_relative_to_it(cli, tmp_path):
    sub = tmp_path / "scenes"
    sub.mkdir()
    (sub / "s.toml").write_text(SMALL + "[output]\npath = '../results/r.h5'\n")
    (tmp_path / "elsewhere").mkdir()
    os.chdir(tmp_path / "elsewhere")
    rc, _ = cli("run", "--quiet", sub / "s.toml")
    assert rc == 0 and (tmp_path / "results" / "r.h5").exists()
    assert not (tmp_path / "elsewhere" / "results").exists()


def test_variants_get_their_own_default_files(cli, tmp_path):
    (tmp_path / "s.toml").write_text(SMALL)
    assert cli("run", "--quiet", "s.toml")[0] == 0
    assert cli("run", "--quiet", "s.toml", "--set", "grid.n=3")[0] == 0
    assert cli("run", "--quiet", "s.toml", "--set", "grid.n=4")[0] == 0
    assert sorted(p.name for p in (tmp_path / "output").glob("*.h5")) == [
        "s.h5", "s__n=3.h5", "s__n=4.h5"]
    rc, err = cli("run", "--quiet", "s.toml", "--set", "grid.n=3")
    assert rc == 2 and "exists" in err


# ---------------------------------------------------------------------------------
# damaged, foreign, empty and partial files, in every command
# ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", DAMAGED)
@pytest.mark.parametrize("command", ["plot", "info", "resume"])
def test_damaged_files_give_one_line_within_seconds(cli, files, command, name):
    before = tree(files)
    t0 = time.monotonic()
    argv = ["run", "--resume", files / name] if command == "resume" else [command, files / name]
    rc, err = cli(*argv)
    assert time.monotonic() - t0 < 10
    assert rc == 2 and WORDS[name] in err, err
    assert tree(files) == before


def test_garbage_bytes_are_an_error_not_garbage(files):
    """Random bytes written over a finished file: an OutputError or the original data, never
    an exception of another kind (HDF5 checksums its metadata; raw data is not checksummed,
    so a flipped data byte can go unseen, which this test does not claim to catch)."""
    try:
        d = stzfield.read_output(files / "garbage.h5")
    except stzfield.OutputError as err:
        assert "garbage.h5" in str(err)
    else:
        assert d["t"].size > 0


def test_resume_refuses_what_it_cannot_continue(cli, files, tmp_path):
    rc, err = cli("run", "--resume", files / "complete.h5")
    assert rc == 2 and "already complete" in err
    with h5py.File(files / "complete.h5", "r+") as f:  # a file of stzfield 0.1 (format 1)
        del f["checkpoint"]
        del f.attrs["stzfield_format"]
        f.attrs["status"] = "failed"
    rc, err = cli("run", "--resume", files / "complete.h5")
    assert rc == 2 and "cannot be resumed" in err
    rc, err = cli("run", "--resume", files / "complete.h5", "-o", "x.h5")
    assert rc == 2 and "give no scene, -o or --force" in err


def test_resume_refuses_a_changed_table(cli, tmp_path):
    (tmp_path / "t.txt").write_text("0 0.17\n0.001 0.19\n")
    (tmp_path / "s.toml").write_text(LONG.replace("profile = 'gaussian'\namplitude = 0.002\n"
                                                  "center = 0.005\nwidth = 5e-4\n",
                                                  "profile = 'table'\ntable = 't.txt'\n")
                                     .replace("h = 0.01", "h = 0.001"))
    rc, _ = cli("run", "--quiet", "s.toml", "-o", "t.h5", "--wall-limit", "1e-9")
    assert rc == 124
    (tmp_path / "t.txt").write_text("0 0.17\n0.001 0.25\n")
    rc, err = cli("run", "--resume", "t.h5")
    assert rc == 2 and "changed since the run was made" in err
    before = tree(tmp_path)
    (tmp_path / "t.txt").unlink()  # gone, or a folder in its place: one line, no traceback
    rc, err = cli("run", "--resume", "t.h5")
    assert rc == 2 and "cannot read the table" in err and len(err.splitlines()) == 1, err
    (tmp_path / "t.txt").mkdir()
    rc, err = cli("run", "--resume", "t.h5")
    assert rc == 2 and "cannot read the table" in err and len(err.splitlines()) == 1, err
    before.pop("t.txt")
    assert tree(tmp_path) == before


def test_plot_argument_errors(cli, files):
    before = tree(files)
    for argv, words in [(["--times", "abc"], "--times"), (["--times", "-1"], ">= 0"),
                        (["--times", "1e9"], "after the last sample"),
                        (["--compare", "x.txt"], ".png")]:
        rc, err = cli("plot", files / "complete.h5", *argv)
        assert rc == 2 and words in err, err
    assert tree(files) == before


# ---------------------------------------------------------------------------------
# concurrent writers
# ---------------------------------------------------------------------------------

# A band run of a few seconds, long enough to be caught running by signals, kills, locks
# and limits on any machine.
LONG = (  # outlasts the writer's first flush (1 s) on a fast machine: about 2.5 s of integration
    "[loading]\nv = 1.0\nh = 0.01\nduration = 0.25\n[initial]\nprofile = 'gaussian'\n"
    "amplitude = 0.002\ncenter = 0.005\nwidth = 5e-4\n[grid]\nn = 128\n"
    "[effects.diffusion]\nenabled = true\nlength = 3.5e-4\n")


def start_run(scene, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "stzfield", "run", "--quiet", str(scene),
                             "-o", str(out), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


def wait_running(out, proc, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if out.exists() and stzfield.file_info(out)["status"] == "running":
                return True
        except stzfield.OutputError:
            pass
        time.sleep(0.02)
    return False


def test_a_second_writer_is_refused(cli, tmp_path):
    (tmp_path / "a.toml").write_text(LONG)
    (tmp_path / "b.toml").write_text(LONG.replace("n = 128", "n = 64"))
    proc = start_run(tmp_path / "a.toml", tmp_path / "same.h5")
    assert wait_running(tmp_path / "same.h5", proc)
    live = stzfield.read_output(tmp_path / "same.h5")  # readable while it runs
    assert live["attrs"]["status"] == "running" and live["t"].size >= 1
    rc, err = cli("run", "b.toml", "-o", "same.h5", "--force")
    assert rc == 2 and "being written by another stzfield process" in err
    rc, err = cli("run", "--resume", "same.h5")
    assert rc == 2 and "being written" in err
    assert proc.wait(timeout=120) == 0
    d = stzfield.read_output(tmp_path / "same.h5")
    assert d["attrs"]["status"] == "complete" and d["chi"].shape[1] == 128
    assert np.all(np.diff(d["t"]) > 0)


def test_full_disk_leaves_a_readable_failed_file(tmp_path):
    """A write error (here the file-size limit, as a full disk would) mid-run: one line,
    exit 2, the file readable up to its last flush and marked failed."""
    # 0.12 s of loading write about 3 MB (compressed). The writer flushes once a second of
    # wall time has passed, so on a fast machine one flush could hold more than the limit
    # and fail with nothing but t = 0 kept (a clean clone met that): here it flushes after
    # every compiled chunk of steps (flush_seconds=0), so the limit falls after the first
    # data flushes and well before the end, whatever the machine's speed
    (tmp_path / "s.toml").write_text(LONG.replace("duration = 0.1", "duration = 0.12"))
    code = ("import functools, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (1_200_000, 1_200_000)); "
            "import stzfield.output as o; o.OutputWriter.__init__ = functools.partialmethod("
            "o.OutputWriter.__init__, flush_seconds=0.0); "
            "from stzfield.cli import console; sys.argv = ['stzfield'] + sys.argv[1:]; console()")
    proc = subprocess.run([sys.executable, "-c", code, "run", "--quiet", str(tmp_path / "s.toml"),
                           "-o", str(tmp_path / "full.h5")], capture_output=True, timeout=300)
    err = proc.stderr.decode()
    assert proc.returncode == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert "cannot write" in err
    d = stzfield.read_output(tmp_path / "full.h5")
    assert d["attrs"]["status"] == "failed" and 0 < d["attrs"]["t_reached"] < 0.12
    assert d["t"].size > 1 and d["t"][-1] <= d["attrs"]["t_reached"]
    assert np.all(np.isfinite(d["mu"]))


EVERYTHING_ON = ["grid.n=8", "loading.duration=0.002", "effects.vibration.enabled=true",
                 "effects.vibration.rho=1e-3", "effects.vibration.profile='bottom'",
                 "effects.diffusion.enabled=true", "effects.diffusion.length=1e-4",
                 "initial.profile='gaussian'", "initial.amplitude=0.01", "initial.width=2e-4"]


def _range_ends():
    import re

    from stzfield.scene import KEYS

    for k in KEYS:
        if k.kind is not float or k.name in ("loading.duration", "output.dt"):
            continue
        m = re.search(r"from (\S+) to (\S+)", k.allowed) or re.search(r"> (\S+) and <= (\S+)", k.allowed)
        lo, hi = float(m.group(1)), float(m.group(2))
        if "> " in k.allowed:
            lo = lo * (1 + 1e-9) if lo > 0 else 1e-300
        yield k.name, lo
        yield k.name, hi


def test_every_number_at_the_ends_of_its_range(tmp_path):
    """Each numeric key at both ends of its allowed range, every effect on: a clean
    SceneError (a rule between keys) or a run to the end with finite μ and χ > 0 - no
    overflow, no hang, no NaN (the ranges exist to guarantee this)."""
    ran = 0
    for key, value in _range_ends():
        try:
            path = stzfield.run(stzfield.make_scene(), tmp_path / "e.h5", progress=False,
                                overwrite=True, wall_limit=60,
                                overrides=[*EVERYTHING_ON, f"{key}={value!r}"])
        except stzfield.SceneError as err:
            assert key.split(".")[-1] in str(err) or "initial" in str(err) or "would write" in str(err)
            continue
        d = stzfield.read_output(path)
        assert d["attrs"]["status"] == "complete", (key, value)
        chi = d["chi"][profile_rows(d)]  # all rows unless output.profile_dt dropped some
        assert profile_rows(d)[[0, -1]].all() and chi.shape[0] >= 2, (key, value)
        assert np.all(np.isfinite(d["mu"])) and np.all(chi > 0) and np.all(np.isfinite(chi))
        ran += 1
    assert ran > 50


def test_solver_failure_is_one_line_and_resumable(cli, tmp_path, monkeypatch, capsys):
    from interrupts import after_each_step
    from stzfield import errors

    def failing(k, integ):
        if k > 30:
            raise errors.SolverError("injected")

    with monkeypatch.context() as mp:
        after_each_step(mp, failing)
        rc, err = cli("run", "--quiet", "-o", "f.h5")
    assert rc == 3 and "injected" in err and "--resume f.h5" in err
    assert stzfield.read_output(tmp_path / "f.h5")["attrs"]["status"] == "failed"
    rc, _ = cli("run", "--quiet", "--resume", "f.h5", "--set", "solver.rtol=1e-7")
    assert rc == 0 and stzfield.read_output(tmp_path / "f.h5")["attrs"]["status"] == "complete"
    capsys.readouterr()
    assert main(["scene", "f.h5"]) == 0  # the stored scene says where a setting changed
    text = capsys.readouterr().out
    assert "# resumed at t = " in text and "solver.rtol 1e-06 -> 1e-07" in text


def test_a_nan_right_side_is_a_solver_error_not_a_loop(tmp_path, monkeypatch):
    """A right side that is NaN from the start (the kernels cannot give one for an
    allowed scene; here it is injected) ends in SolverError at once, before a file."""
    from stzfield.layer import LayerModel

    orig = LayerModel.rhs
    monkeypatch.setattr(LayerModel, "rhs", lambda self, y, out=None, t=0.0: orig(self, y, out, t) * np.nan)
    with pytest.raises(stzfield.SolverError, match="not finite at t = 0"):
        stzfield.run(None, tmp_path / "n.h5", progress=False)
    assert tree(tmp_path) == {}


def test_wall_limit_interrupts_resumably(cli, tmp_path):
    (tmp_path / "s.toml").write_text(LONG)
    rc, err = cli("run", "--quiet", "s.toml", "-o", "w.h5", "--wall-limit", "0.5")
    assert rc == 124 and "wall-time limit" in err
    assert stzfield.read_output(tmp_path / "w.h5")["attrs"]["status"] == "interrupted"


# ---------------------------------------------------------------------------------
# sweeps: validated before compute, stale cases recomputed, failures reported
# ---------------------------------------------------------------------------------

SWEEP_ERRORS = [
    (["--vary", "grid.m=1,2"], "unknown scene key 'grid.m'"),
    (["--vary", "grid.n=4,4"], "are the same case"),
    (["--vary", "grid.n="], "at least one value"),
    (["--vary", "solver.rtol=1e-6,5"], "solver.rtol"),
    (["--vary", "grid.n=1,2", "--vary", "grid.n=3"], "given twice"),
    (["--vary", "grid.n=1,2", "--workers", "0"], "--workers"),
    (["--vary", "grid.n=1,2", "--scheduler", "not an address"], "--scheduler"),
    (["--vary", "grid.n=1,2", "--baseline", "grid.n=abc"], "must be a number"),
    (["--vary", "grid.n=1,2", "--baseline", "loading.v=1"], "not a varied key"),
    (["--vary", "grid.n=1,2", "--baseline", "grid.n=7"], "no case has these values"),
    (["--vary", "grid.n=1,2", "--case-wall-time", "-1"], "--case-wall-time"),
    # silently dropped before
    (["--vary", "loading.v=0.1,0.2", "--set", "loading.v=0.5"],
     "--vary loading.v and --set loading.v = 0.5"),
    (["--vary", "grid.n=1,2", "--set", "output.path=foo.h5"], "--set output.path"),
    (["--vary", "grid.n=1,2", "--baseline", "grid.n=1", "--baseline", "grid.n=2"],
     "--baseline grid.n: given twice"),
]


@pytest.mark.parametrize("argv,words", SWEEP_ERRORS, ids=[" ".join(a)[:40] for a, _ in SWEEP_ERRORS])
def test_sweep_arguments_are_checked_before_any_compute(cli, tmp_path, argv, words):
    (tmp_path / "s.toml").write_text(SMALL)
    before = tree(tmp_path)
    rc, err = cli("sweep", "s.toml", "-o", "sw", *argv)
    assert rc == 2 and words in err, err
    assert tree(tmp_path) == before and not (tmp_path / "sw").exists()


def test_a_sweep_does_not_replace_another_sweeps_summary(cli, tmp_path):
    """A second sweep with other cases into the same folder: refused before any case runs
    unless --force (before, summary.csv and summary.h5 were replaced; the case files were
    protected, the summaries not). The same sweep again reuses its cases."""
    (tmp_path / "s.toml").write_text(SMALL)
    assert cli("sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--vary",
               "loading.v=0.1,0.2")[0] == 0
    assert cli("sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--vary",
               "loading.v=0.1,0.2")[0] == 0
    first = (tmp_path / "sw" / "summary.csv").read_bytes()
    rc, err = cli("sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--vary",
                  "loading.p=4e7,5e7")
    assert rc == 2 and "summary of another sweep" in err
    assert (tmp_path / "sw" / "summary.csv").read_bytes() == first
    assert not any("p=" in p.name for p in (tmp_path / "sw" / "cases").iterdir())
    assert cli("sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--vary",
               "loading.v=0.1,0.2,0.3")[0] == 0  # adding cases keeps the old ones
    assert cli("sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--force", "--vary",
               "loading.p=4e7,5e7")[0] == 0
    (tmp_path / "other").mkdir()  # a foreign file of that name: a CSV without case rows
    (tmp_path / "other" / "summary.csv").write_bytes(b"\x00\x01not a summary")
    rc, err = cli("sweep", "s.toml", "-o", "other", "--workers", "1", "--quiet", "--vary",
                  "loading.v=0.1")
    assert rc == 2 and "not the summary of a stzfield sweep" in err
    assert (tmp_path / "other" / "summary.csv").read_bytes() == b"\x00\x01not a summary"


def test_a_foreign_summary_h5_alone_is_not_replaced(cli, tmp_path):
    """A summary.h5 with no summary.csv beside it: another sweep's (other cases) or a
    foreign file is refused without --force; this sweep's own is replaced."""
    (tmp_path / "s.toml").write_text(SMALL)
    sweep = ["sweep", "s.toml", "-o", "sw", "--workers", "1", "--quiet", "--vary"]
    assert cli(*sweep, "loading.v=0.1,0.2")[0] == 0
    (tmp_path / "sw" / "summary.csv").unlink()
    assert cli(*sweep, "loading.v=0.1,0.2")[0] == 0  # its own summary, without the CSV
    (tmp_path / "sw" / "summary.csv").unlink()
    own = (tmp_path / "sw" / "summary.h5").read_bytes()
    rc, err = cli(*sweep, "loading.p=4e7")
    assert rc == 2 and "summary.h5' is the summary of another sweep (cases this" in err, err
    assert (tmp_path / "sw" / "summary.h5").read_bytes() == own
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "summary.h5").write_bytes(b"precious")
    rc, err = cli("sweep", "s.toml", "-o", "other", "--workers", "1", "--quiet", "--vary",
                  "loading.v=0.1")
    assert rc == 2 and "not the summary of a stzfield sweep" in err, err
    assert (tmp_path / "other" / "summary.h5").read_bytes() == b"precious"
    assert not (tmp_path / "other" / "cases").exists()
    rc, err = cli("sweep", "s.toml", "-o", "other", "--workers", "1", "--quiet", "--force",
                  "--vary", "loading.v=0.1")  # --force replaces stzfield's summaries only
    assert rc == 2 and "not the summary of a stzfield sweep" in err, err
    assert (tmp_path / "other" / "summary.h5").read_bytes() == b"precious"
    (tmp_path / "other" / "summary.csv").write_text("mine\n")  # a CSV that is not ours either
    (tmp_path / "other" / "summary.h5").unlink()
    rc, err = cli("sweep", "s.toml", "-o", "other", "--workers", "1", "--quiet", "--force",
                  "--vary", "loading.v=0.1")
    assert rc == 2 and "not the summary of a stzfield sweep" in err, err
    assert (tmp_path / "other" / "summary.csv").read_text() == "mine\n"


def test_the_python_sweep_may_vary_a_key_the_scene_sets_on_top():
    """stability.check_map varies initial.mu and others over a scene that may set them with
    --set: the varied values win there (only the sweep command refuses both at once)."""
    from stzfield.sweep import plan_cases

    base = stzfield.load_scene("paper_fig4_unvibrated", ["initial.mu=0.01"])
    from pathlib import Path

    rows = plan_cases(base, {"initial.mu": [0.02, 0.03]}, Path("unused"))
    assert [r["scene"]["initial.mu"] for r in rows] == [0.02, 0.03]


def test_bench_and_paper_arguments(cli, tmp_path):
    rc, err = cli("bench", "--methods", "foo")
    assert rc == 2 and "unknown foo" in err
    rc, err = cli("paper", "--workers", "0")
    assert rc == 2 and "--workers" in err
    assert tree(tmp_path) == {}


def test_unreachable_scheduler(cli, tmp_path):
    (tmp_path / "s.toml").write_text(SMALL)
    before = tree(tmp_path)
    rc, err = cli("sweep", "s.toml", "--vary", "grid.n=1,2", "--scheduler", "tcp://127.0.0.1:9",
                  "-o", "sw")
    assert rc == 2 and "cannot reach a Dask scheduler" in err
    assert tree(tmp_path) == before and not (tmp_path / "sw").exists()


def test_stale_cases_are_recomputed_with_force_and_interrupted_ones_resumed(cli, tmp_path):
    from stzfield.sweep import read_summary

    (tmp_path / "s.toml").write_text(SMALL)
    args = ["sweep", "--quiet", "s.toml", "--vary", "initial.chi=0.18,0.2", "-o", "sw",
            "--workers", "1"]
    assert cli(*args)[0] == 0
    rows = read_summary(tmp_path / "sw" / "summary.csv")
    assert [r["skipped"] for r in rows] == [False, False]
    assert cli(*args)[0] == 0  # the same sweep again: reused
    assert all(r["skipped"] for r in read_summary(tmp_path / "sw" / "summary.csv"))
    before = tree(tmp_path / "sw")
    rc, err = cli(*args, "--set", "loading.duration=0.003")  # a changed base scene: not
    assert rc == 2 and "are not this sweep's" in err and "--force" in err  # without --force
    assert tree(tmp_path / "sw") == before
    assert cli(*args, "--set", "loading.duration=0.003", "--force")[0] == 0
    rows = read_summary(tmp_path / "sw" / "summary.csv")
    assert not any(r["skipped"] for r in rows)
    for r in rows:
        assert stzfield.read_output(r["path"])["t"][-1] == pytest.approx(0.003)
    # a case stopped by its wall-time limit: exit 4 with the failure listed, then resumed
    (tmp_path / "long.toml").write_text(LONG)
    long = ["sweep", "--quiet", "long.toml", "--vary", "initial.chi=0.18", "-o", "sl",
            "--workers", "1"]
    rc, err = cli(*long, "--case-wall-time", "1")
    assert rc == 4 and "1 of 1 cases did not complete" in err and "interrupted" in err
    (row,) = read_summary(tmp_path / "sl" / "summary.csv")
    assert row["status"] == "interrupted"
    assert cli(*long)[0] == 0
    (row,) = read_summary(tmp_path / "sl" / "summary.csv")
    alone = stzfield.read_output(stzfield.run(tmp_path / "long.toml", tmp_path / "alone.h5",
                                              progress=False, overrides=["initial.chi=0.18"]))
    np.testing.assert_array_equal(stzfield.read_output(row["path"])["mu"], alone["mu"])


def test_two_sweeps_into_one_folder(tmp_path):
    (tmp_path / "long.toml").write_text(LONG)
    argv = [sys.executable, "-m", "stzfield", "sweep", "--quiet", str(tmp_path / "long.toml"),
            "--vary", "initial.chi=0.18", "-o", str(tmp_path / "sw"), "--workers", "1"]
    first = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not (tmp_path / "sw" / ".summary.csv.lock").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(argv, capture_output=True, timeout=120)
    assert second.returncode == 2 and b"being written by another" in second.stderr
    assert first.wait(timeout=300) == 0


def test_ctrl_c_on_a_sweep_stops_every_case_truthfully_and_the_rerun_resumes(tmp_path):
    """A Ctrl-C reaches the sweep's whole process group (as from a terminal): exit 130, no
    traceback, every case file interrupted, the summary written; the same sweep again
    resumes the cases, and each equals its scene run alone, bitwise."""
    import signal

    from stzfield.sweep import read_summary

    # 0.3 s simulated (about 4 s of integration): a case must outlast the writers' first
    # flush (1 s), when the loop below first sees samples (with 0.1 s one case could finish)
    (tmp_path / "long.toml").write_text(LONG.replace("duration = 0.1", "duration = 0.3"))
    argv = [sys.executable, "-m", "stzfield", "sweep", "--quiet", str(tmp_path / "long.toml"),
            "--vary", "initial.chi=0.18,0.19", "-o", str(tmp_path / "sw"), "--workers", "2"]
    # as from a terminal: a suite started in the background (`pytest &`) ignores SIGINT, and
    # its children would inherit that
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 90
    cases = tmp_path / "sw" / "cases"
    while time.monotonic() < deadline:
        try:
            if sum(stzfield.file_info(f)["n_samples"] > 20 for f in cases.glob("*.h5")) == 2:
                break
        except stzfield.OutputError:
            pass
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    err = err.decode()
    assert proc.returncode == 130 and "Traceback" not in err and err.count("\n") == 1, err
    rows = read_summary(tmp_path / "sw" / "summary.csv")
    assert [r["status"] for r in rows] == ["interrupted", "interrupted"]
    assert not list(cases.glob(".*.lock"))
    assert subprocess.run(argv, capture_output=True, timeout=300).returncode == 0
    for r in read_summary(tmp_path / "sw" / "summary.csv"):
        assert r["status"] == "complete" and not r["skipped"]
        alone = stzfield.run(tmp_path / "long.toml", tmp_path / f"{r['case']}.h5", progress=False,
                             overrides=[f"initial.chi={r['initial.chi']}"])
        a, b = stzfield.read_output(alone), stzfield.read_output(r["path"])
        for k in ("t", "mu", "chi", "gamma_pl"):
            np.testing.assert_array_equal(a[k], b[k])


# ---------------------------------------------------------------------------------
# found by an independent red team (each class it broke, replayed)
# ---------------------------------------------------------------------------------

def run_cli(*argv, timeout=60):
    """The CLI as a separate process: (exit status, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "stzfield", *map(str, argv)],
                          capture_output=True, timeout=timeout)
    return proc.returncode, proc.stderr.decode()


def killed_run(tmp_path, name="k.h5", samples=100):
    (tmp_path / "long.toml").write_text(LONG)
    out = tmp_path / name
    proc = start_run(tmp_path / "long.toml", out)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if stzfield.file_info(out)["n_samples"] > samples:
                break
        except stzfield.OutputError:
            pass
        time.sleep(0.02)
    proc.kill()
    proc.wait()
    return out


def test_a_killed_file_resumes_and_is_replaced_without_a_prior_read(cli, tmp_path):
    out = killed_run(tmp_path)
    rc, err = cli("run", "--quiet", "--resume", out)  # no read_output first
    assert rc == 0, err
    assert stzfield.read_output(out)["attrs"]["status"] == "complete"
    out2 = killed_run(tmp_path, "k2.h5")
    rc, err = cli("info", out2)  # info repairs
    assert rc == 0 and "killed" in capsys_text(err, out2)
    with h5py.File(out2, "r") as f:
        assert f.attrs["status"] == "killed"
    rc, err = cli("run", "--quiet", "long.toml", "-o", out2, "--force")
    assert rc == 0, err


def capsys_text(err, path):
    return stzfield.output.describe(path)


def test_a_truncated_killed_file_is_damaged_not_zeros(cli, tmp_path):
    out = killed_run(tmp_path, samples=300)
    size = out.stat().st_size
    with open(out, "r+b") as fh:
        fh.truncate(size * 6 // 10)
    before = tree(tmp_path)
    for argv in (["info", out], ["plot", out], ["run", "--resume", out]):
        rc, err = cli(*argv)
        assert rc == 2 and "damaged" in err, (argv, err)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("cut", [1, 2, 3])
def test_a_complete_file_cut_short_by_a_few_bytes_is_damaged_and_left_alone(cli, tmp_path, cut):
    """Cut short by fewer bytes than a checksum covers, a complete file opens only as a
    SWMR reader; it was once taken for a killed one and rewritten ("repaired") by info."""
    (tmp_path / "s.toml").write_text(SMALL)
    rc, _ = cli("run", tmp_path / "s.toml", "-o", tmp_path / "c.h5")
    assert rc == 0
    data = (tmp_path / "c.h5").read_bytes()
    (tmp_path / "c.h5").write_bytes(data[:-cut])
    before = tree(tmp_path)
    for argv in (["info", tmp_path / "c.h5"], ["plot", tmp_path / "c.h5"],
                 ["run", "--resume", tmp_path / "c.h5"]):
        rc, err = cli(*argv)
        assert rc == 2 and "damaged" in err, (argv, err)
    with pytest.raises(stzfield.OutputError, match="damaged"):
        stzfield.read_output(tmp_path / "c.h5")
    assert tree(tmp_path) == before


def test_pipes_and_devices_are_refused_at_once(tmp_path):
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    os.mkfifo(tmp_path / "fifo.toml")
    (tmp_path / "s.toml").write_text(SMALL)
    cases = [["info", fifo], ["plot", fifo], ["run", "--resume", fifo], ["run", tmp_path / "s.toml", "-o", fifo],
             ["run", tmp_path / "fifo.toml"], ["run", "/dev/zero"],
             ["run", "--set", "initial.profile='table'", "--set", f"initial.table='{tmp_path / 'fifo.toml'}'",
              "-o", tmp_path / "t.h5"]]
    for argv in cases:
        rc, err = run_cli(*argv, timeout=30)
        assert rc == 2 and "Traceback" not in err and err.count("\n") == 1, (argv, err)
        assert "regular file" in err or "not an output file" in err, (argv, err)


def test_the_shortest_duration_runs_and_shorter_ones_are_refused(cli, tmp_path):
    rc, err = cli("run", "--quiet", "-o", "d.h5", "--set", "loading.duration=1e-9")
    assert rc == 0, err
    assert stzfield.read_output(tmp_path / "d.h5")["attrs"]["status"] == "complete"
    for value in ("1e-12", "5e-324"):
        rc, err = cli("run", "--quiet", "-o", "e.h5", "--set", f"loading.duration={value}")
        assert rc == 2 and "loading.duration" in err


def test_sweeps_keep_relative_tables_and_check_profiles_before_compute(cli, tmp_path):
    from stzfield.sweep import read_summary

    (tmp_path / "ok.txt").write_text("0 0.18\n0.001 0.19\n")
    (tmp_path / "s.toml").write_text(SMALL)
    rc, err = cli("sweep", "--quiet", "s.toml", "--set", "initial.profile='table'", "--set",
                  "initial.table='ok.txt'", "--vary", "grid.n=2,3", "-o", "sp", "--workers", "1")
    assert rc == 0, err
    assert [r["status"] for r in read_summary(tmp_path / "sp" / "summary.csv")] == ["complete"] * 2
    before = tree(tmp_path)
    rc, err = cli("sweep", "s.toml", "--set", "initial.profile='gaussian'", "--set",
                  "initial.amplitude=0.01", "--vary", "initial.width=5e-4,1e-9", "-o", "sg")
    assert rc == 2 and "between cell centres" in err and "initial.width = 1e-09" in err
    assert tree(tmp_path) == before


def test_symlinks_share_the_file_and_its_lock(cli, tmp_path):
    (tmp_path / "long.toml").write_text(LONG)
    proc = start_run(tmp_path / "long.toml", tmp_path / "a.h5")
    assert wait_running(tmp_path / "a.h5", proc)
    (tmp_path / "b.h5").symlink_to(tmp_path / "a.h5")
    assert stzfield.file_info(tmp_path / "b.h5")["status"] == "running"
    rc, err = cli("run", "--resume", "b.h5")
    assert rc == 2 and "being written" in err
    assert proc.wait(timeout=120) == 0
    assert (tmp_path / "b.h5").is_symlink()
    out = killed_run(tmp_path, "real.h5")
    (tmp_path / "link.h5").symlink_to(out)
    rc, err = cli("run", "--quiet", "--resume", "link.h5")
    assert rc == 0, err
    assert (tmp_path / "link.h5").is_symlink()
    assert stzfield.read_output(out)["attrs"]["status"] == "complete"


def test_a_symlink_into_a_missing_folder_is_refused_and_creates_nothing(cli, tmp_path):
    target = tmp_path / "gone" / "deeper" / "x.h5"
    (tmp_path / "dl.h5").symlink_to(target)
    rc, err = cli("run", "--quiet", "-o", "dl.h5")
    assert rc == 2 and "whose folder does not exist" in err
    assert not (tmp_path / "gone").exists()


@pytest.mark.parametrize("argv,words", [
    (["run", "-o", ""], "empty file name"),
    (["run", "--resume", ""], "empty file name"),
    (["run", "--set", 'output.path="a\\u0000.h5"'], "NUL"),
    (["run", "-o", "x" * 300 + ".h5"], "too long"),
    (["run", "--set", "effects.vibration.enabled=true", "--set", "effects.vibration.rho=1e-3",
      "--set", "effects.vibration.schedule='windows'", "--set", 'effects.vibration.windows=["01"]'],
     "effects.vibration.windows"),
    (["run", "--set", "effects.vibration.enabled=true", "--set", "effects.vibration.rho=1e-3",
      "--set", "effects.vibration.schedule='windows'",
      "--set", 'effects.vibration.windows=[["0", "1e-3"]]'], "effects.vibration.windows"),
    (["bench", "--report-only", "-o", "."], "results.json"),
])
def test_more_one_line_errors(cli, tmp_path, argv, words):
    rc, err = cli(*argv)
    assert rc == 2 and words in err, err
    assert tree(tmp_path) == {}


def test_deeply_nested_and_odd_tables(cli, tmp_path):
    (tmp_path / "deep.toml").write_text("[" + ".".join(["a"] * 2000) + "]\nx = 1\n")
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "huge.txt").write_text("0 1e308\n0.001 1e308\n")
    before = tree(tmp_path)
    rc, err = cli("run", "deep.toml")
    assert rc == 2 and "scene" in err
    for table, words in [("empty.txt", "needs >= 2 rows"), ("huge.txt", "from 0.005 to 10")]:
        rc, err = cli("run", "paper_fig4_unvibrated", "--set", "initial.profile='table'",
                      "--set", f"initial.table='{table}'")
        assert rc == 2 and words in err, err
    assert tree(tmp_path) == before
    rc, err = cli("run", "--quiet", "-o", "n.h5", "--set", "initial.profile='noise'", "--set",
                  "initial.amplitude=0.01", "--set", "initial.correlation_length=1.0",
                  "--set", "loading.duration=1e-4")
    assert rc == 0, err


def test_edited_output_files_are_damaged_not_crashes(cli, files):
    edits = {
        "scene_not_toml": lambda f: f.attrs.__setitem__("scene", "loading = 1"),
        "scene_bad_value": lambda f: f.attrs.__setitem__("scene", '[loading]\nduration = "abc"\n'),
        "scene_number": lambda f: f.attrs.__setitem__("scene", 3),
        "t_group": lambda f: (f.__delitem__("t"), f.create_group("t")),
        "no_mu": lambda f: f.__delitem__("mu"),
        "t_2d": lambda f: (f.__delitem__("t"), f.create_dataset("t", data=np.zeros((3, 3)))),
        "extra_group": lambda f: f.create_group("extra"),
    }
    for name, edit in edits.items():
        path = files / f"{name}.h5"
        path.write_bytes((files / "complete.h5").read_bytes())
        with h5py.File(path, "r+") as f:
            edit(f)
        for argv in (["info", path], ["plot", path], ["run", "--resume", path]):
            rc, err = cli(*argv)
            if name == "extra_group" and argv[0] != "run":
                assert rc == 0, (name, argv, err)
            else:
                assert rc == 2, (name, argv, err)


def test_plot_refuses_what_it_cannot_draw_before_writing(cli, tmp_path, files):
    (tmp_path / "s.toml").write_text(LONG)
    rc, _ = cli("run", "--quiet", "s.toml", "-o", "one.h5", "--wall-limit", "1e-9")
    assert rc == 124
    before = tree(tmp_path)
    rc, err = cli("plot", "--log-time", "one.h5")
    assert rc == 2 and "nothing to plot" in err
    rc, err = cli("plot", files / "complete.h5", "--compare", tmp_path / "nowhere" / "x.png")
    assert rc == 2 and "folder does not exist" in err
    assert tree(tmp_path) == before


def test_plots_replace_only_plots(cli, tmp_path, files):
    """A file of a plot's name that is not a plot (a user's PNG or text file, a link to
    anything) is refused before any plot is written, by ``plot``, ``plot --compare`` and
    ``run --plot`` (before the run); --force replaces it, and a link itself, never its
    target. Re-plotting a run replaces its own plots, also those of matplotlib without
    stzfield's mark (older versions); names a run would not write are not checked."""
    import matplotlib.pyplot as plt

    run = tmp_path / "r.h5"
    (tmp_path / "r_slip_rate.png").write_text("a user's notes")
    notes = tmp_path / "notes.txt"
    notes.write_text("precious")
    (tmp_path / "r_stress.png").symlink_to(notes)
    rc, err = cli("run", "--quiet", files / "s.toml", "-o", run, "--plot")
    assert rc == 2 and "r_stress.png' is a symbolic link; pass --force" in err
    assert not run.exists()  # refused before the run
    stzfield.run(files / "s.toml", run, progress=False)
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"\x89PNG\r\n\x1a\n a user's picture")
    before = tree(tmp_path)
    (tmp_path / "r_stress.png").unlink()
    rc, err = cli("plot", run)
    assert rc == 2 and "r_slip_rate.png' exists and is not a plot" in err
    (tmp_path / "r_stress.png").symlink_to(notes)
    assert tree(tmp_path) == before
    rc, err = cli("plot", files / "complete.h5", "--compare", photo)
    assert rc == 2 and "photo.png' exists" in err and tree(tmp_path) == before
    rc, _ = cli("plot", run, "--force")
    assert rc == 0 and notes.read_text() == "precious"
    assert not (tmp_path / "r_stress.png").is_symlink()
    assert (tmp_path / "r_slip_rate.png").read_bytes().startswith(b"\x89PNG")
    fig = plt.figure()
    fig.savefig(tmp_path / "r_chi.png")  # a plot of an older stzfield: matplotlib's, unmarked
    plt.close(fig)
    rc, _ = cli("plot", run)  # its own plots: replaced without --force
    assert rc == 0
    rc, _ = cli("plot", files / "complete.h5", "--compare", photo, "--force")
    assert rc == 0 and photo.read_bytes() != b"\x89PNG\r\n\x1a\n a user's picture"
    assert not list(tmp_path.glob(".*.png"))  # no temporary file left
    one = tmp_path / "one.h5"  # one cell: no profiles plot, so a file of that name is not ours
    (tmp_path / "one_profiles.png").write_text("a user's notes")
    rc, _ = cli("run", "--quiet", files / "s.toml", "--set", "grid.n=1", "-o", one, "--plot")
    assert rc == 0 and (tmp_path / "one_profiles.png").read_text() == "a user's notes"


def test_resume_with_plot_is_refused_without_pointing_at_force(cli, tmp_path, files):
    (tmp_path / "s.toml").write_text(LONG)
    rc, _ = cli("run", "--quiet", "s.toml", "-o", "one.h5", "--wall-limit", "1e-9")
    assert rc == 124
    (tmp_path / "one_stress.png").write_text("a user's notes")
    rc, err = cli("run", "--resume", "one.h5", "--plot", "--quiet")
    assert rc == 2 and "plot the run later with stzfield plot one.h5 --force" in err, err
    rc, err = cli("run", "--resume", "one.h5", "--plot", "--force")
    assert rc == 2 and "give no scene, -o or --force" in err


def test_a_sweep_does_not_overwrite_a_case_scene_it_did_not_write(cli, tmp_path):
    """cases/<case>.toml that is not the case's own scene (a user's file, a link to
    anything) is refused before any case runs; --force replaces it (a link itself, never
    its target); the sweep's own scene files are rewritten as they were."""
    (tmp_path / "base.toml").write_text(SMALL)
    rc, _ = cli("sweep", "base.toml", "--vary", "loading.v=0.5,1.0", "--workers", "1",
                "-o", "S", "--quiet")
    assert rc == 0
    cases = tmp_path / "S" / "cases"
    notes = tmp_path / "notes.txt"
    notes.write_text("precious")
    (cases / "base__v=2.0.toml").symlink_to(notes)
    (cases / "base__v=3.0.toml").write_text("# a user's file\n")
    before = tree(tmp_path)
    rc, err = cli("sweep", "base.toml", "--vary", "loading.v=0.5,1.0,2.0,3.0", "--workers", "1",
                  "-o", "S", "--quiet")
    assert rc == 2 and "not this case's scene" in err and "--force" in err, err
    assert tree(tmp_path) == before
    rc, _ = cli("sweep", "base.toml", "--vary", "loading.v=0.5,1.0,2.0,3.0", "--workers", "1",
                "-o", "S", "--quiet", "--force")
    assert rc == 0 and notes.read_text() == "precious"
    assert not (cases / "base__v=2.0.toml").is_symlink()
    assert "v = 3.0" in (cases / "base__v=3.0.toml").read_text()
    rc, _ = cli("sweep", "base.toml", "--vary", "loading.v=0.5,1.0,2.0,3.0", "--workers", "1",
                "-o", "S", "--quiet")
    assert rc == 0  # its own case files: reused, nothing to refuse
    (tmp_path / "base.toml").write_text("[grid]\nn = 2\n[loading]\nduration = 0.002\n")
    (cases / "base__v=0.5.toml").write_text("# edited\n" + (cases / "base__v=0.5.toml").read_text())
    rc, _ = cli("sweep", "base.toml", "--vary", "loading.v=0.5,1.0,2.0,3.0", "--workers", "1",
                "-o", "S", "--quiet")
    assert rc == 0  # the same scenes in another order, a comment: still this sweep's
    assert not list(cases.glob(".*"))  # no temporary file left


UNWRITABLE = "/proc/stzfield-test"  # no process may create anything there, root included


@pytest.mark.parametrize("argv, words", [
    (["scene", "paper_fig4_unvibrated", "-o", "nodir/x.toml"], "folder does not exist"),
    (["scene", "paper_fig4_unvibrated", "-o", "d.toml", "--force"], "is a folder"),
    (["scene", "paper_fig4_unvibrated", "-o", "p.toml", "--force"], "not a stzfield scene"),
    (["lab", "steady", "paper_fig4_unvibrated", "--v", "1", "-o", UNWRITABLE], "cannot write"),
    (["stability", "paper_fig4_unvibrated", "--v", "1", "--k", "1e12", "-o", UNWRITABLE],
     "cannot write"),
    (["lab", "step", "paper_fig4_unvibrated", "--v", "1"], "does not apply to 'lab step'"),
    (["lab", "steady", "paper_fig4_unvibrated", "--to", "1"], "does not apply"),
    (["lab", "steady", "paper_fig4_unvibrated", "--holds", "1"], "does not apply"),
    (["lab", "shs", "paper_fig4_unvibrated", "--at", "0.001"], "does not apply"),
    (["lab", "steady", "paper_fig4_unvibrated", "--hol", "1"], "unrecognized"),
    (["stability", "paper_fig4_unvibrated", "--v", "1", "--workers", "1"], "--check"),
    (["stability", "paper_fig4_unvibrated", "--v", "1", "--set", "loading.v=5"], "from --v"),
    (["stability", "paper_fig4_unvibrated", "--v", "1", "--k", "1e12", "--set",
      "loading.stiffness=5e12"], "from --k"),
    (["stability", "paper_fig4_unvibrated", "--v", "1", "--rho", "0.1", "--set",
      "effects.vibration.rho=0.2"], "from --rho"),
    (["fit", "velocity_step", "--free", "material.eps0", "--spread", "3"], "--spread"),
    (["lab", "steady", "paper_fig4_unvibrated", "--v", "1", "-o", ""], "empty name"),
    (["sweep", "paper_fig4_unvibrated", "--vary", "loading.v=0.1", "-o", ""], "empty name"),
    (["fit", "velocity_step", "--free", "material.eps0", "-o", "fk"], "is a folder"),
    (["fit", "velocity_step", "--free", "material.eps0", "--workers", "1", "--set",
      "initial.profile=gaussian", "--set", "initial.amplitude=0.01", "--set", "grid.n=4",
      "--set", "initial.width=1e-5"], "between cell centres"),
])
def test_options_and_outputs_refused_before_compute(cli, tmp_path, argv, words):
    """What a command cannot honour (an output it cannot write, an option that does not
    apply to it, a --set its own options replace, a scene a run would refuse) is one line,
    exit 2, before anything is computed or written."""
    (tmp_path / "d.toml").mkdir()
    (tmp_path / "fk" / "fit_runs.npz").mkdir(parents=True)
    (tmp_path / "p.toml").write_text('[project]\nname = "not-a-scene"\n')  # e.g. pyproject.toml
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    rc, err = cli(*argv)
    assert rc == 2 and words in err, err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "p.toml").read_text() == '[project]\nname = "not-a-scene"\n'


def test_plot_into_an_unwritable_folder_is_refused_before_any_plot(cli, files, tmp_path):
    before = tree(files)
    rc, err = cli("plot", files / "complete.h5", "--compare", f"{UNWRITABLE}/x.png")
    assert rc == 2, err
    assert tree(files) == before


def test_info_reports_every_file_and_a_bad_one_does_not_hide_the_rest(cli, files, capsys):
    from stzfield.cli import main

    capsys.readouterr()
    rc = main(["info", str(files / "complete.h5"), str(files / "empty.h5"),
               str(files / "complete.h5")])
    out, err = capsys.readouterr()
    assert rc == 2 and out.count("complete.h5: complete") == 2
    assert err.count("\n") == 1 and "empty.h5" in err and "Traceback" not in err


@pytest.mark.parametrize("limit", [float("nan"), -1.0, 0.0, "5", float("inf")])
def test_run_refuses_a_wall_limit_that_is_not_a_time(tmp_path, limit):
    with pytest.raises(stzfield.SceneError, match="wall_limit"):
        stzfield.run("paper_fig4_unvibrated", tmp_path / "w.h5", progress=False, wall_limit=limit)
    assert not any(tmp_path.iterdir())


def test_the_modules_of_the_python_calls_load_on_first_use():
    import subprocess

    code = ("import stzfield; print(stzfield.sweep.sweep.__name__, stzfield.accuracy.estimate"
            ".__name__, stzfield.lab.write_lab.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["sweep", "estimate", "write_lab"]


def test_a_table_with_a_byte_order_mark_reads_as_without(tmp_path):
    from stzfield.profiles import interpolate_table

    z = np.array([0.001, 0.009])
    (tmp_path / "plain.txt").write_text("0 0.18\n0.01 0.2\n")
    (tmp_path / "bom.txt").write_bytes(b"\xef\xbb\xbf0 0.18\n0.01 0.2\n")
    np.testing.assert_array_equal(interpolate_table(tmp_path / "bom.txt", "initial.table", z, "chi"),
                                  interpolate_table(tmp_path / "plain.txt", "initial.table", z, "chi"))


def test_python_calls_of_lab_and_stability_check_their_values():
    from stzfield.lab import steady_curve
    from stzfield.stability import stability_map

    scene = stzfield.load_scene("paper_fig4_unvibrated")
    for call in (lambda: stability_map(scene, [], [1e12]), lambda: stability_map(scene, [1.0], [-1.0]),
                 lambda: stability_map(scene, [1.0], [1e12], axis="foo"),
                 lambda: steady_curve(scene, []), lambda: steady_curve(scene, "1"),
                 lambda: steady_curve(scene, [np.nan])):
        with pytest.raises(stzfield.SceneError):
            call()


def test_a_killed_output_file_is_a_record_of_what_it_vouches_for(tmp_path):
    from stzfield.records import read_record

    out = killed_run(tmp_path, "k.h5", samples=50)
    rec = read_record(out)  # no read_output first: the record reader repairs it as info does
    d = stzfield.read_output(out)
    assert d["attrs"]["status"] == "killed" and len(d["t"]) > 50
    np.testing.assert_array_equal(rec.t, d["t"])
    np.testing.assert_array_equal(rec.mu, d["mu"])
    assert "[loading]" in rec.meta["scene_toml"]


def test_estimate_goes_through_every_file_and_says_which_missed_its_target(cli, tmp_path):
    for name, sets in (("u.h5", ["accuracy.target=1e-9", "accuracy.max_refinements=0"]),
                       ("b.h5", [])):
        stzfield.run("paper_fig4_unvibrated", tmp_path / name, progress=False,
                     overrides=["loading.duration=0.006", *sets], accuracy=False)
    rc, err = cli("estimate", "--quiet", "u.h5", "b.h5")
    assert rc == 5 and "u.h5" in err and "above accuracy.target" in err
    assert stzfield.read_output(tmp_path / "b.h5")["attrs"].get("error_estimate")
