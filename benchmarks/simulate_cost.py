"""What ``runner.simulate`` (the runs of a fit) costs, compiled (``stepper.advance_times``)
and through the Python loop (``Stepper.rodas4`` off), and that both read the same numbers.

    python benchmarks/simulate_cost.py [--rtol 1e-9] [--times 1001] [--repeat 5]

Each shipped scene named below is read at ``--times`` equally spaced times over its
duration, with slip rates and extrema, at the fits' default tolerance; medians of
``--repeat`` calls after one warm-up. Prints a table.
"""

import argparse
import statistics
import time

import numpy as np

import stzfield
from stzfield import stepper
from stzfield.runner import simulate

SCENES = [("paper_fig4_unvibrated", []), ("paper_fig4_vibrated", []), ("lab_velocity_step", []),
          ("lab_normal_stress_step", []), ("lab_oscillation", ["loading.duration=0.1"]),
          ("vibration_bottom_L0.2mm", ["grid.n=16", "loading.duration=0.01"]),
          ("shear_band_seeded", ["grid.n=32", "loading.duration=0.004"])]


def clock(scene, times, repeat):
    simulate(scene, times, extrema=True)
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = simulate(scene, times, extrema=True)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls), res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtol", type=float, default=1e-9)
    ap.add_argument("--times", type=int, default=1001)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"runner.simulate, rtol {args.rtol:g}, {args.times} times, slip rates and extrema "
          f"(stzfield {stzfield.__version__}; medians of {args.repeat})\n")
    print("| scene | N | steps | compiled [ms] | Python loop [ms] | ratio | same numbers |")
    print("|---|---|---|---|---|---|---|")
    compiled = stepper.Stepper.rodas4
    for name, over in SCENES:
        scene = stzfield.load_scene(name, [*over, f"solver.rtol={args.rtol!r}"])
        times = np.linspace(0.0, scene["loading.duration"], args.times)
        fast, a = clock(scene, times, args.repeat)
        stepper.Stepper.rodas4 = lambda self: False
        try:
            slow, b = clock(scene, times, args.repeat)
        finally:
            stepper.Stepper.rodas4 = compiled
        same = a["stats"] == b["stats"] and all(
            np.array_equal(a[k], b[k], equal_nan=True)
            for k in ("mu", "p", "slip", "slip_rate", "chi", "extrema"))
        print(f"| {name} {' '.join(over)} | {scene['grid.n']} | {a['stats']['steps']} | "
              f"{fast * 1e3:.1f} | {slow * 1e3:.1f} | {slow / fast:.1f} | {'yes' if same else 'NO'} |")


if __name__ == "__main__":
    main()
