"""Nothing lost: a run killed with SIGKILL leaves a readable file, and --resume finishes it."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import stzfield
from stzfield.output import read_output

SCENE = """
[loading]
duration = 0.05
[grid]
n = 32
[initial]
profile = "gaussian"
amplitude = 0.001
[solver]
rtol = 1e-8
atol = 1e-11
[output]
dt = 1e-5
"""


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    scene_file = tmp_path / "s.toml"
    scene_file.write_text(SCENE)
    ref = read_output(stzfield.run(str(scene_file), tmp_path / "ref.h5", progress=False))
    out = tmp_path / "killed.h5"
    proc = subprocess.Popen([sys.executable, "-m", "stzfield", "run", "--quiet", str(scene_file),
                             "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    t_kill = 0.0
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
        if out.exists():
            try:
                d = read_output(out)
            except (OSError, KeyError):
                continue
            if d["t"].size > 200:
                os.kill(proc.pid, signal.SIGKILL)
                t_kill = d["t"][-1]
                break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "run finished before it could be killed"
    assert 0 < t_kill < 0.05
    killed = read_output(out)  # readable after SIGKILL
    assert killed["attrs"]["status"] == "running"
    assert killed["t"].size >= 200 and np.all(np.isfinite(killed["mu"]))
    assert killed["t"][-1] < 0.05
    # a killed file is not complete and cannot be mistaken for one
    assert stzfield.run(resume=out, progress=False) == out
    done = read_output(out)
    assert done["attrs"]["status"] == "complete"
    assert np.all(np.diff(done["t"]) > 0) and done["t"][-1] == pytest.approx(0.05)
    np.testing.assert_allclose(done["chi"][-1], ref["chi"][-1], rtol=1e-4)
    assert done["mu"][-1] == pytest.approx(ref["mu"][-1], abs=1e-4)
    grid = np.linspace(0, 0.05, 5001)
    diff = np.abs(np.interp(grid, done["t"], done["mu"]) - np.interp(grid, ref["t"], ref["mu"]))
    assert np.median(diff) < 1e-6
    assert done["attrs"]["solver_steps"] > 0
    with pytest.raises(stzfield.SceneError, match="already complete"):
        stzfield.run(resume=out, progress=False)


def test_resume_refuses_physics_changes(tmp_path):
    path = tmp_path / "r.h5"
    with pytest.raises(stzfield.solvers.SolverError):
        from stzfield import solvers

        orig = solvers.Rodas4.step
        calls = {"n": 0}

        def failing(self):
            calls["n"] += 1
            if calls["n"] > 30:
                raise solvers.SolverError("injected")
            orig(self)

        solvers.Rodas4.step = failing
        try:
            stzfield.run(None, path, progress=False)
        finally:
            solvers.Rodas4.step = orig
    d = read_output(path)
    assert d["attrs"]["status"] == "failed" and "--resume" in d["attrs"]["error"]
    with pytest.raises(stzfield.SceneError, match="keeps its physics"):
        stzfield.run(resume=path, overrides=["loading.v=1.0"], progress=False)
    stzfield.run(resume=path, overrides=["solver.rtol=1e-7"], progress=False)
    d = read_output(path)
    assert d["attrs"]["status"] == "complete" and d["t"][-1] == pytest.approx(0.01)
    assert "rtol = 1e-07" in d["attrs"]["scene"]
