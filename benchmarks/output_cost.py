"""What a run's output costs next to its integration, per accepted step, and the file size.

    python benchmarks/output_cost.py [--repeat 3] [--n N]
    python benchmarks/output_cost.py --compression [--repeat 7]
    python benchmarks/output_cost.py --thread [--repeat 5]

For the homogeneous paper scene (N = 1; also over 0.2 s, ten times its duration, sampled as densely, where the
output of its 15,000 more steps stands out of the timings' scatter) and the h = 1 mm band
scene at N = 128 and 1024 (each also with profiles every millisecond,
``output.profile_dt = 1e-3``) it times (only the cases of N cells with --n), warm
kernel cache, the best of --repeat:

- the whole ``stzfield.run`` call (model, integration, sampling, writer, file), over the
  scene's duration T and over T/10 (same ``output.dt``): the latter is the run's fixed
  cost (checks, the file's creation and closing) plus its first steps;
- the integration alone: the same integrator taking the same steps from the same start,
  with no sampler, no writer and no file (the compiled stepper with its sampling off,
  and the Python steps it leaves, exactly as in the run).

The output per step is what the run costs beyond its integration, between T/10 and T,
per accepted step there; its share of the integration is per step too; the file size is
per simulated second. Run it with ``PYTHONPATH=<an older checkout>`` to measure that
version the same way (before the compiled stepper the integration alone is the Python
loop of ``integrators.base.integrate``; cases with keys it does not know are skipped).

``--compression`` instead times whole runs of shear_band_h1mm with the profiles stored
under gzip level 4 (the default), level 1 and no compression, and gives the file sizes.
``--thread`` times whole runs with the writer thread (the default), with the writer alone
in the run's thread, and alone with its datasets looked up by name at every write (the
writer of 0.3.5), and the CPU time that each costs the machine (a sweep that keeps every
core busy pays the CPU time, not the wall time).
"""

import argparse
import contextlib
import functools
import resource
import shutil
import tempfile
import time
from pathlib import Path

import stzfield
from stzfield import runner
from stzfield.integrators.base import integrate
from stzfield.vibration import Vibration

CASES = [("paper_fig4_unvibrated", []), ("paper_fig4_unvibrated", ["loading.duration=0.2", "output.dt=2e-5"]),
         ("shear_band_h1mm", []),
         ("shear_band_h1mm", ["output.profile_dt=1e-3"]), ("shear_band_h1mm", ["grid.n=1024"]),
         ("shear_band_h1mm", ["grid.n=1024", "output.profile_dt=1e-3"])]
THREAD_CASES = [("paper_fig4_unvibrated", ["loading.duration=0.2", "output.dt=2e-5"]),
                ("shear_band_seeded", []), ("shear_band_h1mm", []),
                ("shear_band_h1mm", ["grid.n=1024"]), ("vibration_bottom_L0.2mm", []),
                ("shear_band_h1mm", ["grid.n=64", "solver.method='radau'"])]


def integration_alone(scene):
    """Wall time [s] and accepted steps of the run's integration without its output."""
    vib = Vibration(scene)
    model = runner.build_model(scene, vib)
    y0 = runner.initial_vector(scene, model)
    t0 = time.perf_counter()
    integ = runner.segmented(scene, model, vib, 0.0, y0)
    try:
        from stzfield.stepper import integrate as compiled
    except ImportError:  # before the compiled stepper
        integrate(integ)
    else:
        compiled(integ, model)
    return time.perf_counter() - t0, integ.stats["steps"]


def timed(scene, folder, repeat):
    """(best run wall, best integration-alone wall, steps, file) of ``repeat`` runs."""
    runs, alone = [], []
    for r in range(repeat + 1):  # the first warms the kernel cache
        path = Path(folder) / f"{r}.h5"
        t0 = time.perf_counter()
        stzfield.run(scene, path, progress=False)
        wall = time.perf_counter() - t0
        a, steps_alone = integration_alone(scene)
        if r:
            runs.append(wall)
            alone.append(a)
    steps = int(stzfield.read_output(path)["attrs"]["solver_steps"])
    assert steps == steps_alone, (steps, steps_alone)
    return min(runs), min(alone), steps, path


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--n", type=int, help="only the cases with this many cells")
    ap.add_argument("--compression", action="store_true",
                    help="instead: shear_band_h1mm's whole run with the profiles' gzip level "
                         "4 (the default), level 1 and no compression, in turns")
    ap.add_argument("--thread", action="store_true",
                    help="instead: whole runs with the writer thread and with the writer "
                         "alone, in turns, with their CPU time")
    args = ap.parse_args()
    print(f"stzfield {stzfield.__version__} ({Path(stzfield.__file__).parent})\n")
    if args.compression:
        return compression(args.repeat)
    if args.thread:
        return thread(args.repeat)
    print("| scene | options | N | steps | fixed: run over T/10 [ms] | run [µs/step] "
          "| integration alone [µs/step] | output [µs/step] | output / integration "
          "| file [MB per simulated s] |\n|---|---|---|---|---|---|---|---|---|---|")
    done = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name, over in CASES:
            try:
                scene = stzfield.load_scene(name, overrides=over)
            except stzfield.SceneError as err:
                if args.n is None:
                    print(f"| {name} | {' '.join(over)} | skipped: {err} |")
                continue
            if args.n is not None and scene["grid.n"] != args.n:
                continue
            done += 1
            T = scene["loading.duration"]
            short = scene.derive([f"loading.duration={T / 10!r}",
                                  f"output.dt={scene['output.dt'] or T / 1000!r}"])
            folder = Path(tempfile.mkdtemp(dir=tmp))
            run, alone, steps, path = timed(scene, folder, args.repeat)
            size = path.stat().st_size
            shutil.rmtree(folder)
            folder.mkdir()
            run_s, alone_s, steps_s, _ = timed(short, folder, args.repeat)
            shutil.rmtree(folder)
            k = steps - steps_s
            run_us, int_us = 1e6 * (run - run_s) / k, 1e6 * (alone - alone_s) / k
            print(f"| {name} | {' '.join(over) or '-'} | {scene['grid.n']} | {steps} | "
                  f"{1e3 * run_s:.1f} | {run_us:.1f} | {int_us:.1f} | {run_us - int_us:.1f} | "
                  f"{(run_us - int_us) / int_us:.2f} | "
                  f"{size / 1e6 / T:.1f} |", flush=True)
    if not done:
        print(f"(no case has N = {args.n})")


def in_turns(scene, settings, repeat):
    """{setting: (least wall [s], least CPU time of the process [s], file size [bytes])} of
    ``repeat`` whole runs of ``scene`` per setting, the settings in turns; each setting is a
    context manager that patches the package for the runs made under it."""
    walls, cpus, sizes = ({k: [] for k in settings} for _ in range(3))
    with tempfile.TemporaryDirectory() as tmp:
        stzfield.run(scene, Path(tmp) / "warm.h5", progress=False)
        for _ in range(repeat):
            for k, patch in settings.items():
                path = Path(tmp) / "c.h5"
                with patch():
                    c0, t0 = _cpu(), time.perf_counter()
                    stzfield.run(scene, path, progress=False, overwrite=True)
                    walls[k].append(time.perf_counter() - t0)
                    cpus[k].append(_cpu() - c0)
                sizes[k] = path.stat().st_size
    return {k: (min(walls[k]), min(cpus[k]), sizes[k]) for k in settings}


def _cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@contextlib.contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def compression(repeat):
    """Whole runs of shear_band_h1mm with the profiles under gzip level 4 (the default),
    level 1 and no compression (``output.COMPRESSION``), in turns, and the file sizes."""
    from stzfield import output

    default = output.COMPRESSION
    settings = {"gzip 4 + shuffle (default)": default,
                "gzip 1 + shuffle": dict(default, compression_opts=1), "none": {}}
    scene = stzfield.load_scene("shear_band_h1mm")
    res = in_turns(scene, {k: functools.partial(_patched, output, "COMPRESSION", v)
                           for k, v in settings.items()}, repeat)
    print(f"shear_band_h1mm, N = {scene['grid.n']}, whole runs, least of {repeat}\n")
    print("| χ(z, t), γ̇pl(z, t) stored with | run [ms] | file [MB] |\n|---|---|---|")
    for k, (wall, _, size) in res.items():
        print(f"| {k} | {1e3 * wall:.0f} | {size / 1e6:.2f} |")


class _ByName:
    """``OutputWriter.ds`` as 0.3.5 had it: each dataset looked up by name when used."""

    def __init__(self, f):
        self.f = f

    def __getitem__(self, name):
        return self.f[name]


@contextlib.contextmanager
def _by_name():
    from stzfield import output

    init = output.OutputWriter.__init__

    def looked_up(self, *a, **k):
        init(self, *a, **k)
        self.ds = _ByName(self.f)

    with _patched(output.OutputWriter, "stream", False), \
            _patched(output.OutputWriter, "__init__", looked_up):
        yield


def thread(repeat):
    """Whole runs with the writer thread (the default), with the writer alone
    (``OutputWriter.stream = False``), and alone with its datasets looked up by name at
    every write (as 0.3.5)."""
    from stzfield import output

    settings = {"thread": functools.partial(_patched, output.OutputWriter, "stream", True),
                "alone": functools.partial(_patched, output.OutputWriter, "stream", False),
                "by name": _by_name}
    print(f"whole runs, least of {repeat}, in turns; CPU: user + system time of the process, "
          "both threads\n")
    print("| scene | options | N | steps | run: thread [ms] | writer alone [ms] | alone, "
          "by name (0.3.5) [ms] | thread / 0.3.5 | CPU: thread [ms] | alone [ms] | by name "
          "[ms] |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for name, over in THREAD_CASES:
        scene = stzfield.load_scene(name, overrides=over)
        res = in_turns(scene, settings, repeat)
        with tempfile.TemporaryDirectory() as tmp:
            steps = stzfield.read_output(stzfield.run(scene, Path(tmp) / "s.h5", progress=False))[
                "attrs"]["solver_steps"]
        walls = " | ".join(f"{1e3 * res[k][0]:.0f}" for k in settings)
        cpus = " | ".join(f"{1e3 * res[k][1]:.0f}" for k in settings)
        print(f"| {name} | {' '.join(over) or '-'} | {scene['grid.n']} | {steps} | {walls} | "
              f"{res['thread'][0] / res['by name'][0]:.2f} | {cpus} |", flush=True)


if __name__ == "__main__":
    main()
