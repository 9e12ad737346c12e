"""The compiled stepper (``stepper.advance``) stores exactly what the Python path stores.

Every run of the default integrator goes through ``advance`` where it can; these tests
run the same scenes with it switched off (``Stepper.usable`` False: ``Rodas4.step`` and
``Sampler.__call__`` for every step) and require the two files to be equal bit for bit:
every dataset, the solver statistics and the final checkpoint.
"""

import h5py
import numpy as np
import pytest

import stzfield
from stzfield import stepper
from stzfield.errors import SolverError
from stzfield.integrators import rodas4
from stzfield.output import SLOTS

SCENES = {
    "homogeneous": ("paper_fig3_p45", ["loading.duration=0.01"]),
    "vibrated, depth-varying": ("vibration_bottom_L0.2mm", ["grid.n=24", "loading.duration=0.008"]),
    "band": ("shear_band_h1mm", ["grid.n=48", "loading.duration=0.012"]),
    "band, refined grid": ("shear_band_h1mm", ["grid.n=40", "loading.duration=0.012",
                                               "grid.spacing='refined'"]),
    "band, profiles every ms": ("shear_band_h1mm", ["grid.n=32", "loading.duration=0.012",
                                                    "output.profile_dt=1e-3"]),
    "vibration windows": ("shear_band_h1mm", [
        "grid.n=32", "loading.duration=0.012", "effects.vibration.enabled=true",
        "effects.vibration.rho=1e-4", "effects.vibration.schedule='windows'",
        "effects.vibration.windows=[[0.0031, 0.0047]]"]),
    "normal-stress step": ("lab_normal_stress_step", []),
    "oscillating load point": ("lab_oscillation", ["loading.duration=0.1"]),
    "vibration ramp (Python)": ("paper_fig4_vibrated", [
        "effects.vibration.schedule='ramp'", "effects.vibration.points=[[0.002, 0], [0.01, 1]]"]),
}
CHECKPOINT = [i for i, name in enumerate(SLOTS) if name not in ("seq", "crc", "wall_time")]


def _run(path, scene, fast, monkeypatch, rows=None, codes=None):
    """Run the scene; ``codes`` collects what each ``advance`` call returned and the steps
    it took."""
    with monkeypatch.context() as mp:
        advance = stepper.advance

        def counted(*a):
            code, n_rows = advance(*a)
            if codes is not None:
                codes.append((code, int(a[1][0])))
            return code, n_rows

        mp.setattr(stepper, "advance", counted)
        if not fast:
            mp.setattr(stepper.Stepper, "usable", lambda self: False)
        if rows:
            init = stepper.Stepper.__init__
            mp.setattr(stepper.Stepper, "__init__",
                       lambda self, *a, **k: init(self, *a, **{**k, "rows": rows}))
        stzfield.run(scene, path, progress=False)
    return path


def assert_same_files(a, b, status="complete"):
    with h5py.File(a) as fa, h5py.File(b) as fb:
        assert set(fa) == set(fb)
        for key in fa:
            x, y = fa[key][()], fb[key][()]
            if key == "checkpoint":  # the last one written (flush times differ)
                x, y = x[np.argmax(x[:, 0])][CHECKPOINT], y[np.argmax(y[:, 0])][CHECKPOINT]
            assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), key
        for key in fa.attrs:
            if key.startswith("solver_") and key != "solver_wall_time":
                assert fa.attrs[key] == fb.attrs[key], key
        assert fa.attrs["status"] == fb.attrs["status"] == status


@pytest.mark.parametrize("case", SCENES)
def test_compiled_steps_store_what_python_stores(tmp_path, monkeypatch, case):
    name, over = SCENES[case]
    scene = stzfield.load_scene(name, over)
    codes = []
    fast = _run(tmp_path / "fast.h5", scene, True, monkeypatch, codes=codes)
    slow = _run(tmp_path / "slow.h5", scene, False, monkeypatch)
    assert_same_files(fast, slow)
    d = stzfield.read_output(fast)
    assert d["t"].size > 100
    compiled, steps = sum(n for _, n in codes), d["attrs"]["solver_steps"]
    if "Python" in case:  # the ramp's segment in Python, the others compiled
        assert 0 < compiled < 0.5 * steps
    else:
        assert compiled > 0.9 * steps


def test_a_full_buffer_hands_back_and_goes_on(tmp_path, monkeypatch):
    """A buffer of 8 rows: chunks end early (FULL) and a step with more candidate samples
    than fit (regular samples every 2 µs) is taken in Python while the buffer grows, so
    that the later steps are compiled again; the file is the same."""
    scene = stzfield.load_scene("paper_fig4_unvibrated", ["output.dt=2e-6"])
    codes = []
    small = _run(tmp_path / "small.h5", scene, True, monkeypatch, rows=8, codes=codes)
    slow = _run(tmp_path / "slow.h5", scene, False, monkeypatch)
    assert_same_files(small, slow)
    assert (stepper.FULL, 0) in codes and any(c == stepper.FULL and n for c, n in codes)
    assert sum(n for _, n in codes) > 0.9 * stzfield.read_output(small)["attrs"]["solver_steps"]


def test_a_collapsing_step_size_fails_the_same_way(tmp_path, monkeypatch):
    """A step size that falls below its floor after rejections, a dozen steps into the
    run: the same error and the same failed file, its checkpoint's next step size
    included (the controller's, not the collapsed one: a resume with a looser rtol tries
    again from there)."""
    init = rodas4.Rodas4.__init__

    def floor(self, *a, **k):
        init(self, *a, **k)
        self.min_step = 2.5e-8  # the event's steps reach below it after rejections

    monkeypatch.setattr(rodas4.Rodas4, "__init__", floor)
    scene = stzfield.load_scene("paper_fig3_p45", ["loading.duration=0.01"])
    errors, codes = [], []
    for fast in (True, False):
        path = tmp_path / f"{fast}.h5"
        with pytest.raises(SolverError, match="step size collapsed") as err:
            _run(path, scene, fast, monkeypatch, codes=codes)
        errors.append(str(err.value).replace(str(path), "FILE"))
        info = stzfield.file_info(path)
        assert info["attrs"]["solver_steps"] > 5 and info["attrs"]["solver_rejected"] > 0
        assert info["checkpoint"].h_next >= 2.5e-8, info["checkpoint"].h_next
    assert codes[-1][0] == stepper.COLLAPSED and errors[0] == errors[1]
    assert_same_files(tmp_path / "True.h5", tmp_path / "False.h5", status="failed")


SIMULATE = {  # runner.simulate: the fit's reads of a run
    "homogeneous, fit tolerance": ("paper_fig4_unvibrated", ["solver.rtol=1e-9"]),
    "velocity step": ("lab_velocity_step", []),
    "normal-stress step": ("lab_normal_stress_step", []),
    "vibrated, depth-varying": ("vibration_bottom_L0.2mm", ["grid.n=16", "loading.duration=0.01"]),
    "vibration windows": ("paper_fig4_vibrated", ["effects.vibration.schedule='windows'",
                                                  "effects.vibration.windows=[[0.0031, 0.0047]]"]),
    "vibration ramp (rates in Python)": ("paper_fig4_vibrated", [
        "effects.vibration.schedule='ramp'", "effects.vibration.points=[[0.002, 0], [0.01, 1]]"]),
    "oscillating load point (81 extrema: ext grows)": ("lab_oscillation", ["loading.duration=0.1"]),
}


@pytest.mark.parametrize("case", SIMULATE)
def test_simulate_compiled_reads_what_python_reads(monkeypatch, case):
    """``runner.simulate`` through ``advance_times`` (and ``read_times`` after its Python
    steps) and through ``Rodas4.step`` and its Python reads alone (Stepper off): the same
    states, pressures, slip rates, extrema and statistics, bit for bit, with rates and
    without, also at the forcing's switching times."""
    from stzfield.runner import simulate

    from stzfield.runner import build_model
    from stzfield.vibration import Vibration

    name, over = SIMULATE[case]
    scene = stzfield.load_scene(name, over)
    T = scene["loading.duration"]
    vib = Vibration(scene)
    switches = [*vib.breaks(0.0, T), *build_model(scene, vib).loading.breaks(0.0, T)]
    times = np.unique([*np.linspace(0.0, 0.9 * T, 777), *switches])  # ρ there: the next segment's
    calls = []
    chunk_times = stepper.Stepper.chunk_times

    def counted(self, *a, **k):
        res = chunk_times(self, *a, **k)
        calls.append(res[0])
        return res

    for rates in (True, False):
        with monkeypatch.context() as mp:
            mp.setattr(stepper.Stepper, "chunk_times", counted)
            fast = simulate(scene, times, rates=rates, extrema=True)
        with monkeypatch.context() as mp:  # no compiled chunks, no compiled reads
            mp.setattr(stepper.Stepper, "rodas4", lambda self: False)
            slow = simulate(scene, times, rates=rates, extrema=True)
        for key in ("mu", "p", "slip", "slip_rate", "chi", "extrema"):
            assert np.array_equal(fast[key], slow[key], equal_nan=True), key
        assert fast["stats"] == slow["stats"]
        assert np.isfinite(fast["slip_rate"]).all() == rates and fast["extrema"].shape[1] > 3
        assert sum(calls) > 0.9 * fast["stats"]["steps"]
        calls.clear()


@pytest.mark.parametrize("n", [*range(1, 140), 255, 256, 257, 1000, 1024, 4097])
def test_pairwise_sum_is_numpys_to_the_last_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        a = rng.standard_normal(n) * np.exp(rng.uniform(-20, 20, n))
        assert stepper.pairwise_sum(a, n, np.empty(300), 44) == np.add.reduce(a)
