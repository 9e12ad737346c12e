"""Velocity step and slide-hold-slide on the homogeneous layer, with loading schedules.

    python benchmarks/lab_protocols.py

Velocity step: the shipped scene lab_velocity_step (0.1 → 1 m/s at 30 ms, loading stiffness
10 G/h, steady sliding): the steady μ before, the peak right after the step (direct effect)
and the new steady μ. Slide-hold-slide: the same layer sliding at 0.1 m/s, held (v = 0) for
1, 10 and 100 ms, re-sheared for 10 ms after each hold: μ and χ at the end of each hold and
the peak μ on re-shear. Prints both tables.
"""

import tempfile
from pathlib import Path

import numpy as np

import stzfield


def main():
    with tempfile.TemporaryDirectory() as tmp:
        d = stzfield.read_output(stzfield.run("lab_velocity_step", Path(tmp) / "vs.h5",
                                              progress=False))
        t, mu, chi = d["t"], d["mu"], d["chi"][:, 0]
        i = np.searchsorted(t, 0.03)
        print("| velocity step | μ | χ |\n|---|---|---|")
        print(f"| steady at 0.1 m/s | {mu[i - 1]:.5f} | {chi[i - 1]:.4f} |")
        print(f"| peak after the step | {mu[i:].max():.5f} | |")
        print(f"| steady at 1 m/s | {mu[-1]:.5f} | {chi[-1]:.4f} |\n")
        holds, t0, pts = (1e-3, 1e-2, 1e-1), 0.03, []
        for hold in holds:
            pts += [[t0, 0.0], [t0 + hold, 0.1]]
            t0 += hold + 0.01
        scene = stzfield.load_scene("lab_velocity_step", [f"loading.points={pts}",
                                                          f"loading.duration={t0}"])
        d = stzfield.read_output(stzfield.run(scene, Path(tmp) / "shs.h5", progress=False))
    t, mu, chi = d["t"], d["mu"], d["chi"][:, 0]
    print("| hold [s] | μ before | μ at end of hold | χ before | χ at end of hold | peak μ on "
          "re-shear | Δμ peak |\n|---|---|---|---|---|---|---|")
    for hold, (a, b) in zip(holds, zip(pts[0::2], pts[1::2])):
        before = np.searchsorted(t, a[0]) - 1
        end = np.searchsorted(t, b[0]) - 1
        after = (t >= b[0]) & (t <= b[0] + 0.01)
        print(f"| {hold:g} | {mu[before]:.5f} | {mu[end]:.5f} | {chi[before]:.5f} | "
              f"{chi[end]:.5f} | {mu[after].max():.5f} | {mu[after].max() - mu[before]:.2e} |")


if __name__ == "__main__":
    main()
