"""SIGINT, SIGTERM and SIGKILL at random moments of a shear-band run: every file tells the
truth (status, how far it got, samples that are exactly the uninterrupted run's first
samples), and every resumed run equals the uninterrupted one bit for bit (rodas4, whose
whole state is (t, y, step size): see stzfield.run)."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import stzfield
from stzfield.output import read_output

DURATION = 0.1  # s: the run outlasts the writer's first flush (1 s) on a fast machine too
SCENE = f"""
[loading]
v = 1.0
h = 0.01
duration = {DURATION}
[initial]
profile = "gaussian"
chi = 0.18
amplitude = 0.002
center = 0.005
width = 5e-4
[grid]
n = 128
[effects.diffusion]
enabled = true
length = 3.5e-4
[output]
dt = 2e-5
"""
DATASETS = ("t", "mu", "slip_rate", "slip", "chi", "gamma_pl", "rho_factor", "band_center",
            "band_width", "localization_index", "peak_to_mean", "z", "rho_profile")
EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGKILL: -signal.SIGKILL}
STATUS = {signal.SIGINT: "interrupted", signal.SIGTERM: "interrupted", signal.SIGKILL: "killed"}
# s after start: the run ends after 2.5 to 6 s (by the machine's speed); before 0.3 s Python
# itself starts
MOMENTS = np.random.default_rng(20261214).uniform(0.3, 2.4, size=(3, 20))


# a child whose profiles are stored in chunks of 4 rows: the writer thread has a block in
# flight most of the time, whenever the signal comes
SMALL_CHUNKS = ("import sys; import stzfield.output as o; o.CHUNK_VALUES = 512; "
                "from stzfield.cli import console; sys.argv = ['stzfield'] + sys.argv[1:]; console()")


def cases():
    for i, sig in enumerate((signal.SIGINT, signal.SIGTERM, signal.SIGKILL)):
        for j, delay in enumerate(MOMENTS[i]):
            marks = () if j < 2 else (pytest.mark.slow,)
            yield pytest.param(sig, float(delay), None, id=f"{sig.name}-{delay:.2f}s", marks=marks)
        delay = float(MOMENTS[i][-1])
        yield pytest.param(sig, delay, SMALL_CHUNKS, id=f"{sig.name}-{delay:.2f}s-small-chunks")


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    (d / "band.toml").write_text(SCENE)
    return d / "band.toml", read_output(stzfield.run(d / "band.toml", d / "ref.h5", progress=False))


def assert_prefix(d, ref, complete):
    n = d["t"].size
    assert 1 <= n <= ref["t"].size
    for k in DATASETS:
        want = ref[k] if k in ("z", "rho_profile") else ref[k][:n]
        np.testing.assert_array_equal(d[k], want, err_msg=k)
    if complete:
        assert n == ref["t"].size


def interrupt(scene, out, sig, delay, code=None):
    start = ["-c", code] if code else ["-m", "stzfield"]
    proc = subprocess.Popen([sys.executable, *start, "run", "--quiet", str(scene),
                             "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(delay)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err.decode()


@pytest.mark.parametrize("sig,delay,code", list(cases()))
def test_signal_leaves_a_truthful_file_that_resumes_exactly(tmp_path, ref, sig, delay, code):
    scene, r = ref
    out = tmp_path / "run.h5"
    rc, err = interrupt(scene, out, sig, delay, code)
    assert "Traceback" not in err
    if rc == 0:  # finished before the signal: then it is the whole run
        assert_prefix(read_output(out), r, complete=True)
        return
    assert rc == EXIT[sig] or (rc == -sig and not out.exists()), (rc, err)
    if sig != signal.SIGKILL and "came as the run ended" in err:  # after the last step
        assert err.count("\n") == 1 and "is complete" in err
        assert_prefix(read_output(out), r, complete=True)
        return
    if not out.exists():  # stopped before its first checkpoint: no file, nothing claimed
        assert not [p for p in tmp_path.iterdir() if not p.name.startswith(".")]
        again = subprocess.run([sys.executable, "-m", "stzfield", "run", "--quiet", str(scene),
                                "-o", str(out)], capture_output=True, timeout=120)
        assert again.returncode == 0, again.stderr  # the path is free to use again
        return
    if sig != signal.SIGKILL:
        assert f"--resume {out}" in err and err.count("\n") == 1
    d = read_output(out)  # repairs a killed file
    assert d["attrs"]["status"] == STATUS[sig]
    # t_reached = DURATION: SIGKILL after the last step, while the file was being finished
    assert d["attrs"]["t_reached"] <= DURATION and "--resume" in d["attrs"]["error"]
    assert d["attrs"]["t_reached"] < DURATION or sig == signal.SIGKILL
    assert d["t"][-1] <= d["attrs"]["t_reached"]
    assert_prefix(d, r, complete=False)
    with h5py.File(out) as f:  # plain h5py (and so xarray) opens it
        assert f.attrs["status"] == STATUS[sig]
    assert not list(tmp_path.glob(".*.lock"))
    stzfield.run(resume=out, progress=False)
    done = read_output(out)
    assert done["attrs"]["status"] == "complete"
    assert_prefix(done, r, complete=True)
    assert done["attrs"]["solver_steps"] == r["attrs"]["solver_steps"]


def test_sigkill_after_a_known_number_of_samples(tmp_path, ref):
    """Killed while it runs (polled, not timed): the same truths hold."""
    scene, r = ref
    out = tmp_path / "k.h5"
    proc = subprocess.Popen([sys.executable, "-m", "stzfield", "run", "--quiet", str(scene),
                             "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
        try:
            if out.exists() and stzfield.file_info(out)["n_samples"] > 300:
                break
        except stzfield.OutputError:
            pass
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert stzfield.file_info(out)["status"] == "killed"
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(out, "r")  # before the repair, only a SWMR reader can open it ...
    d = read_output(out)
    assert d["t"].size > 300 and d["attrs"]["status"] == "killed"
    with h5py.File(out, "r") as f:  # ... after it, anyone, and still compressed
        assert f["t"].shape[0] == d["t"].size
        for name in ("chi", "gamma_pl"):
            assert (f[name].compression, f[name].shuffle) == ("gzip", True), name
    assert_prefix(d, r, complete=False)
    stzfield.run(resume=out, progress=False)
    assert_prefix(read_output(out), r, complete=True)


def test_in_process_interrupts_at_many_steps_resume_exactly(tmp_path, ref, monkeypatch):
    """The signal flag checked after step k, for k spread over the whole run (events
    included), then resumed: bitwise equal every time, with the same step count. After
    the last step the run is complete, and says so (it still exits 143)."""
    from interrupts import sigterm_run

    scene, r = ref
    steps = r["attrs"]["solver_steps"]
    for k in [*np.linspace(1, steps - 1, 4).astype(int), steps]:
        out = tmp_path / f"s{k}.h5"
        err = sigterm_run(monkeypatch, scene, out, lambda n, integ, k=k: n == k)
        assert err.exit_code == 143
        attrs = read_output(out)["attrs"]
        if k == steps:
            assert "came as the run ended" in str(err) and attrs["status"] == "complete"
            assert_prefix(read_output(out), r, complete=True)
            continue
        assert attrs["status"] == "interrupted" and attrs["t_reached"] < DURATION
        stzfield.run(resume=out, progress=False)
        done = read_output(out)
        assert_prefix(done, r, complete=True)
        assert done["attrs"]["solver_steps"] == steps


@pytest.mark.parametrize("stop_at_step", [None, 3])
def test_ctrl_c_twice_while_the_file_is_finished_leaves_its_attributes_whole(
        tmp_path, monkeypatch, stop_at_step):
    """Two SIGINTs in the middle of writing the final attributes (after the checkpoint,
    before status and t_reached): they wait until the file is whole, then the run reports
    them (RunInterrupted: a complete file says so). Plain h5py then reads the same status,
    t_reached and statistics as stzfield; a run stopped by SIGTERM before stays
    interrupted and resumable."""
    from interrupts import sigterm_run
    from stzfield import output

    finish = output.OutputWriter.finish

    def finish_under_ctrl_c(self, checkpoint, stats, error=""):
        close = self.f.close

        def close_then_ctrl_c():
            close()
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)

        self.f.close = close_then_ctrl_c
        return finish(self, checkpoint, stats, error)

    monkeypatch.setattr(output.OutputWriter, "finish", finish_under_ctrl_c)
    scene = tmp_path / "s.toml"
    scene.write_text("[loading]\nduration = 0.002\n")
    out = tmp_path / "s.h5"
    if stop_at_step is None:
        with pytest.raises(stzfield.RunInterrupted, match="came as the run ended.* is complete") as e:
            stzfield.run(scene, out, progress=False)
        assert e.value.exit_code == 130
        status = "complete"
    else:
        sigterm_run(monkeypatch, scene, out, lambda n, integ: n == stop_at_step)
        status = "interrupted"
    with h5py.File(out) as f:
        attrs = dict(f.attrs)
    d = read_output(out)
    assert attrs["status"] == d["attrs"]["status"] == status
    assert attrs["t_reached"] == d["attrs"]["t_reached"] >= d["t"][-1]
    assert (attrs["t_reached"] == 0.002) == (status == "complete")
    assert attrs["solver_steps"] == d["attrs"]["solver_steps"] > 0
    if stop_at_step is not None:
        monkeypatch.undo()
        stzfield.run(resume=out, progress=False)
        assert read_output(out)["attrs"]["status"] == "complete"


def test_a_second_ctrl_c_while_a_stopped_run_is_wrapped_up_waits(tmp_path, monkeypatch):
    """SIGINT after step 3, then a second SIGINT while the stopped run closes its progress
    bar and writes its last checkpoint: the file is still finished whole (interrupted, with
    t_reached), and the run raises RunInterrupted, not a bare KeyboardInterrupt."""
    from interrupts import after_each_step
    from stzfield import runner

    close = runner._Progress.close

    def close_under_ctrl_c(self, *a, **k):
        os.kill(os.getpid(), signal.SIGINT)
        return close(self, *a, **k)

    monkeypatch.setattr(runner._Progress, "close", close_under_ctrl_c)
    after_each_step(monkeypatch, lambda n, integ: n == 3 and os.kill(os.getpid(), signal.SIGINT))
    scene = tmp_path / "s.toml"
    scene.write_text("[loading]\nduration = 0.002\n")
    out = tmp_path / "s.h5"
    with pytest.raises(stzfield.RunInterrupted, match="interrupted by SIGINT") as err:
        stzfield.run(scene, out, progress=False)
    assert err.value.exit_code == 130
    with h5py.File(out) as f:
        assert f.attrs["status"] == "interrupted" and 0 < f.attrs["t_reached"] < 0.002
    monkeypatch.undo()
    stzfield.run(resume=out, progress=False)
    assert read_output(out)["attrs"]["status"] == "complete"


SWALLOWING = """
import ctypes, os, signal, sys, time
from stzfield import cli

@ctypes.CFUNCTYPE(None)
def hook():  # Python that C code calls, as llvmlite's object-cache hook while numba compiles
    os.kill(os.getpid(), getattr(signal, sys.argv[1]))
    for _ in range(1000):
        pass

def work(argv):
    t = time.monotonic()
    hook()
    time.sleep(5)
    if sys.argv[2] == "broken":  # what C code left half done fails next
        raise RuntimeError("no compiled object yet")
    print(f"not interrupted after {time.monotonic() - t:.1f} s")
    return 0

cli._main = work
cli.console()
"""


@pytest.mark.parametrize("after", ["sleeps", "broken"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_that_c_code_swallows_still_stops_the_command(tmp_path, sig, after):
    """A signal whose handler runs inside a callback from C (numba compiling the kernels
    when the CI's SIGTERM came) is raised again outside it: one line, the signal's exit
    status, no traceback, and no work after it; a failure it caused reports the signal."""
    script = tmp_path / "swallow.py"
    script.write_text(SWALLOWING)
    got = subprocess.run([sys.executable, str(script), sig.name, after], capture_output=True,
                         text=True, timeout=60, preexec_fn=lambda: signal.signal(
                             signal.SIGINT, signal.SIG_DFL))
    assert got.returncode == EXIT[sig], got
    assert "Traceback" not in got.stderr and "ignored" not in got.stderr
    assert got.stderr.count("\n") == 1 and sig.name in got.stderr
    assert got.stdout == "", "the signal was lost: the work ran on"


def test_a_swallowed_signal_pending_when_the_run_starts_stops_it_truthfully(tmp_path, ref):
    """A swallowed SIGTERM not yet raised again when the run's own handler takes over
    becomes its stop flag: the run stops at its first step, resumably, not at a random
    line later."""
    from stzfield import errors

    scene, r = ref
    out = tmp_path / "p.h5"
    errors.SWALLOWED[:] = [errors.RunInterrupted("swallowed", signal.SIGTERM)]
    try:
        with pytest.raises(errors.RunInterrupted) as got:
            stzfield.run(scene, out, progress=False)
    finally:
        pending, errors.SWALLOWED[:] = list(errors.SWALLOWED), []
    assert not pending
    assert got.value.exit_code == 143
    d = read_output(out)
    assert d["attrs"]["status"] == "interrupted" and d["t"].size <= 2
    stzfield.run(resume=out, progress=False)
    assert_prefix(read_output(out), r, complete=True)
