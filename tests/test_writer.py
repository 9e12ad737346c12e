"""The writer thread (``OutputWriter._stream``): whole chunks of samples go to the file while
the run steps on. Files must be what the writer stores alone, bit for bit, and a write
error in the thread must fail the run as one in the run's own thread does."""

import functools
import subprocess
import sys
import threading

import numpy as np
import pytest

import stzfield
from stzfield import output, stepper
from test_stepper import SCENES, assert_same_files

CASES = ["homogeneous", "band", "band, profiles every ms", "vibration ramp (Python)"]


def _run(path, scene, monkeypatch, stream, jobs):
    with monkeypatch.context() as mp:
        mp.setattr(output.OutputWriter, "stream", stream)
        start = output._Job.start

        def counted(job):
            jobs.append((job.start_row, job.rows))
            start(job)

        mp.setattr(output._Job, "start", counted)
        after = output.OutputWriter._after_append

        def joined(writer):  # each block done before the next append: blocks at every chunk
            if writer._job is not None:
                assert writer._job.done.wait(60)
            after(writer)

        mp.setattr(output.OutputWriter, "_after_append", joined)
        mp.setattr(stepper.Stepper, "chunk", functools.partialmethod(stepper.Stepper.chunk,
                                                                     budget=1e-6))
        stzfield.run(scene, path, progress=False)
    return path


@pytest.mark.parametrize("case", CASES)
def test_the_writer_thread_stores_what_the_writer_alone_stores(tmp_path, monkeypatch, case):
    """Chunks of 8 rows, compiled calls of a step or two, and each block finished before the
    next sample comes, so that dozens of blocks are written in the thread; each ends on a
    chunk's end. (How blocks in flight meet checkpoints and signals: tests/test_signals.py.)"""
    name, over = SCENES[case]
    scene = stzfield.load_scene(name, over)
    monkeypatch.setattr(output, "CHUNK_VALUES", 8 * scene["grid.n"])
    jobs, none = [], []
    threaded = _run(tmp_path / "threaded.h5", scene, monkeypatch, True, jobs)
    alone = _run(tmp_path / "alone.h5", scene, monkeypatch, False, none)
    assert_same_files(threaded, alone)
    assert none == [] and len(jobs) >= 10
    assert all((a + k) % 8 == 0 for a, k in jobs)
    starts = [a for a, _ in jobs]
    assert starts == sorted(starts) and len(set(starts)) == len(starts)


def test_no_writer_thread_beside_python_steps(tmp_path, monkeypatch):
    """Another method's steps are Python's and hold the GIL: the run writes its samples
    itself (with the thread such runs were 1-6 % slower)."""
    scene = stzfield.load_scene("shear_band_h1mm", ["grid.n=32", "loading.duration=0.004",
                                                    "solver.method='radau'"])
    monkeypatch.setattr(output, "CHUNK_VALUES", 8 * 32)
    jobs = []
    d = stzfield.read_output(_run(tmp_path / "r.h5", scene, monkeypatch, True, jobs))
    assert jobs == [] and d["t"].size > 80 and d["attrs"]["status"] == "complete"


SCENE = ("[loading]\nv = 1.0\nh = 0.01\nduration = 0.02\n[initial]\nprofile = 'gaussian'\n"
         "amplitude = 0.002\ncenter = 0.005\nwidth = 5e-4\n[grid]\nn = 64\n"
         "[effects.diffusion]\nenabled = true\nlength = 3.5e-4\n[output]\ndt = 2e-5\n")
FULL = ("import errno, functools, sys, threading, time, h5py; import stzfield.output as o\n"
        "o.CHUNK_VALUES = 64 * 16; seen = []; setitem = h5py.Dataset.__setitem__\n{setup}\n"
        "def full(self, key, value):\n"
        "    if {when}:\n"
        "        raise OSError(errno.ENOSPC, 'No space left on device')\n"
        "    setitem(self, key, value)\n"
        "h5py.Dataset.__setitem__ = full\n"
        "finish = o.OutputWriter.finish\n"
        "def finishing(self, *a):\n"
        "    seen.append('finish')\n"
        "    return finish(self, *a)\n"
        "o.OutputWriter.finish = finishing\n"
        "o.OutputWriter.__init__ = functools.partialmethod(o.OutputWriter.__init__, "
        "flush_seconds={flush})\n"
        "from stzfield.cli import console; sys.argv = ['stzfield'] + sys.argv[1:]; console()")
# when the disk is full (a condition on the write, set-up lines, the flush interval): the
# thread's third block, with checkpoints every 50 ms; the thread's block in flight when the
# run ends (each block waits for the final flush); the final flush without the thread
# (the checkpoint is written in place, so it finds room); no room for the final attributes
IN_THREAD = "threading.current_thread().name == 'stzfield-writer'"
WHEN = {"third block": (f"{IN_THREAD} and (seen.append(1) or len(seen) > 2 * len(o.SERIES "
                        "+ o.FIELDS))", "", 0.05),
        "block in flight at the end": (
            f"{IN_THREAD} and 'finish' in seen",
            "write = o._Job._write\ndef late(job):\n"
            f"    while {IN_THREAD} and 'finish' not in seen:\n"
            "        time.sleep(0.001)\n    write(job)\no._Job._write = late", 100),
        "final flush": ("'finish' in seen and self.name != '/checkpoint'",
                        "o.OutputWriter.stream = False", 100),
        "final attributes": ("False", "o.FINAL_ROOM = 1 << 62", 0.05)}


@pytest.mark.parametrize("when", WHEN)
def test_a_full_disk_fails_the_run_truthfully(tmp_path, when):
    """A full disk: one line, exit 2, and a file readable up to the last checkpoint that
    reached it, marked failed (a complete run whose final attributes found no room: complete,
    with its statistics from the checkpoint); a resume ends as the whole run."""
    (tmp_path / "s.toml").write_text(SCENE)
    whole = stzfield.read_output(stzfield.run(tmp_path / "s.toml", tmp_path / "whole.h5",
                                              progress=False))
    out = tmp_path / "full.h5"
    cond, setup, flush = WHEN[when]
    code = FULL.format(when=cond, setup=setup, flush=flush)
    proc = subprocess.run([sys.executable, "-c", code, "run", "--quiet",
                           str(tmp_path / "s.toml"), "-o", str(out)], capture_output=True,
                          timeout=300)
    err = proc.stderr.decode()
    assert proc.returncode == 2 and "Traceback" not in err and err.count("\n") == 1, err
    d = stzfield.read_output(out)
    if when == "final attributes":
        assert "cannot write the final attributes" in err and "file is closed" in err
        assert d["attrs"]["status"] == "complete" and "final attributes" in d["attrs"]["error"]
        info = subprocess.run([sys.executable, "-m", "stzfield", "info", str(out)],
                              capture_output=True, text=True)
        assert info.returncode == 0 and f"{out}: complete" in info.stdout, info
        assert f"{whole['attrs']['solver_steps']} steps" in info.stdout, info.stdout
        assert d["attrs"]["solver_steps"] == whole["attrs"]["solver_steps"]
        for name in ("t", "mu", "chi", "slip_rate", "band_width"):
            assert np.array_equal(d[name], whole[name], equal_nan=True), name
        return
    assert f"cannot write '{out}'" in err and "No space left on device" in err
    assert d["attrs"]["status"] == "failed" and d["attrs"]["t_reached"] < 0.02
    assert d["t"][-1] <= d["attrs"]["t_reached"]
    assert f"up to t = {d['attrs']['t_reached']:.9g} s" in err
    for name in ("t", "mu", "chi", "slip_rate"):
        assert np.array_equal(d[name], whole[name][:d["t"].size], equal_nan=True), name
    stzfield.run(resume=out, progress=False)
    done = stzfield.read_output(out)
    assert done["attrs"]["status"] == "complete"
    for name in ("t", "mu", "chi", "slip_rate", "band_width"):
        assert np.array_equal(done[name], whole[name], equal_nan=True), name


@pytest.mark.parametrize("when", ["before", "half-started", "racing", "after"])
def test_a_second_ctrl_c_out_of_the_threads_start(tmp_path, monkeypatch, when):
    """KeyboardInterrupt (a second Ctrl-C) raised by Thread.start() before the thread runs,
    while it is half started (it has an ident but is not marked started: join() would
    raise), at once after it starts (the thread and the run race for the block) or once it
    has written it: the block is written once, by one side, without a traceback;
    the file is interrupted, holds a prefix of the run and resumes to the whole run."""
    name, over = SCENES["band"]
    scene = stzfield.load_scene(name, over)
    whole = stzfield.read_output(stzfield.run(scene, tmp_path / "whole.h5", progress=False))
    monkeypatch.setattr(output, "CHUNK_VALUES", 8 * scene["grid.n"])
    start, fired = output._Job.start, []

    def interrupted(job):
        if not fired:
            fired.append(job.rows)
            if when == "after":
                start(job)
                assert job.done.wait(60)
            elif when == "racing":
                start(job)
            elif when == "half-started":
                job._ident = threading.get_ident()
            raise KeyboardInterrupt
        start(job)

    monkeypatch.setattr(output._Job, "start", interrupted)
    with pytest.raises(stzfield.RunInterrupted, match="second SIGINT"):
        stzfield.run(scene, tmp_path / "cut.h5", progress=False)
    monkeypatch.undo()
    assert fired
    cut = stzfield.read_output(tmp_path / "cut.h5")
    assert cut["attrs"]["status"] == "interrupted"
    for key in ("t", "mu", "chi", "gamma_pl"):
        assert np.array_equal(cut[key], whole[key][:cut["t"].size], equal_nan=True), key
    stzfield.run(resume=tmp_path / "cut.h5", progress=False)
    done = stzfield.read_output(tmp_path / "cut.h5")
    assert done["attrs"]["status"] == "complete"
    for key in ("t", "mu", "chi", "gamma_pl", "band_width"):
        assert np.array_equal(done[key], whole[key], equal_nan=True), key
