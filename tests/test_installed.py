"""Works as installed: a wheel built from this tree, installed into a fresh virtual
environment outside it (reusing this environment's libraries), runs the default scene and
a shipped scene by name with no source tree; the paper (quick) and the bench (smoke) too,
with ``-m slow`` (they compile every method's kernels for the installed copy: a minute)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def stz(tmp_path_factory):
    """stz(*argv) runs the installed command in a folder outside the tree; returns stdout."""
    tmp_path = tmp_path_factory.mktemp("installed")
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir",
                    str(dist), str(ROOT)], check=True, capture_output=True, timeout=600)
    (wheel,) = dist.glob("stzfield-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                   check=True, timeout=300)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", "--force-reinstall",
                    str(wheel)], check=True, capture_output=True, timeout=600)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(MPLBACKEND="Agg", OMP_NUM_THREADS="1", PATH=f"{venv / 'bin'}:{env['PATH']}")
    where = subprocess.run([str(py), "-c", "import stzfield; print(stzfield.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout
    assert str(venv) in where and str(ROOT) not in where  # the installed copy, not the tree

    def call(*argv, timeout=900):
        proc = subprocess.run([str(venv / "bin" / "stzfield"), *argv], cwd=work, env=env,
                              capture_output=True, text=True, timeout=timeout)
        assert proc.returncode == 0, (argv, proc.stderr[-2000:])
        return proc.stdout

    call.work = work
    return call


def test_wheel_in_a_fresh_venv_runs_the_default_and_a_shipped_scene(stz):
    stz("run", "--quiet", "--plot")
    assert (stz.work / "output" / "default_chi.png").exists()
    stz("run", "--quiet", "paper_fig4_vibrated", "--set", "loading.duration=0.005")
    assert "shear_band_seeded" in stz("scenes")


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_runs_the_paper_and_the_bench(stz):
    stz("paper", "--quick", "-o", "paper")
    assert (stz.work / "paper" / "fig5.md").exists() and (stz.work / "paper" / "fig1.png").exists()
    stz("bench", "--smoke", "-o", "bench")
    assert "rodas4" in (stz.work / "bench" / "README.md").read_text()
