"""What a run's output costs next to its integration, per accepted step, and the file size.

    python benchmarks/output_cost.py [--repeat 3] [--n N]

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
"""

import argparse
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
    args = ap.parse_args()
    print(f"stzfield {stzfield.__version__} ({Path(stzfield.__file__).parent})\n")
    print("| scene | options | N | steps | fixed: run over T/10 [ms] | run [µs/step] "
          "| integration alone [µs/step] | output [µs/step] | output / integration "
          "| file [MB per simulated s] |\n|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, over in CASES:
            try:
                scene = stzfield.load_scene(name, overrides=over)
            except stzfield.SceneError as err:
                print(f"| {name} | {' '.join(over)} | skipped: {err} |")
                continue
            if args.n is not None and scene["grid.n"] != args.n:
                continue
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


if __name__ == "__main__":
    main()
