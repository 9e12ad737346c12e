"""What a fit costs: runs and wall time of fitting each shipped record from its shipped
scene, in this process and on a local Dask cluster of 2 worker processes, and how close
the fit lands to the true values. Writes docs/fit/cost.md (and prints it).

    python benchmarks/fit_cost.py [--profile-points K]

Run it alone on the machine: the wall times are the measurement.
"""

import argparse
import math
import time
from pathlib import Path

import stzfield
from stzfield.fit import fit
from stzfield.records import read_record

FREE = {
    "velocity_step": ["material.eps0", "material.chi_hat0", "material.eps1"],
    "stick_slip": ["material.eps0", "material.chi_hat0"],
    "vibrated": ["material.A0", "effects.vibration.rho"],
}
OUT = Path(__file__).resolve().parents[1] / "docs" / "fit" / "cost.md"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile-points", type=int, default=8)
    args = ap.parse_args()
    rows = []
    for name, free in FREE.items():
        rec = read_record(name)
        sc = stzfield.load_scene(rec.meta["scene"])
        truth = dict((k.strip(), float(v)) for k, v in
                     (p.split("=") for p in rec.meta["true"].split(",")))
        walls, fits = {}, {}
        for workers in (0, 2):
            t0 = time.perf_counter()
            fits[workers] = fit(sc, rec, free, workers=workers,
                                profile_points=args.profile_points)
            walls[workers] = time.perf_counter() - t0
        res = fits[0]
        assert (fits[2].x == res.x).all(), "parallel and serial fits differ"
        p = res.problem
        off = max(abs(res.x[j] - (math.log(truth[k]) if p.log[j] else truth[k]))
                  / res.sigma_x[j] for j, k in enumerate(p.free))
        rows.append((name, len(free), len(rec), res.runs, res.run_wall, walls[0], walls[2],
                     walls[0] / walls[2], off, res.chi2_red, all(res.constrained)))
        print(rows[-1], flush=True)
    head = ("| record | free keys | samples | runs | in runs (serial) [s] | serial wall [s] | "
            "2 Dask workers wall [s] | speed-up | max \\|fit − truth\\|/σ | χ²/(m − n) | all "
            "constrained |\n|---|---|---|---|---|---|---|---|---|---|---|")
    body = "\n".join(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.1f} | {r[5]:.1f} | "
                     f"{r[6]:.1f} | {r[7]:.2f} | {r[8]:.2f} | {r[9]:.3f} | "
                     f"{'yes' if r[10] else 'no'} |" for r in rows)
    text = (f"# Cost of a fit\n\n`python benchmarks/fit_cost.py` (stzfield {stzfield.__version__}, "
            f"{args.profile_points} profile points per key, solver rtol 1e-9): each shipped "
            "record fitted from its shipped scene's values, once in this process and once on "
            "a local Dask cluster of 2 worker processes (2 cores). \"runs\" counts every model "
            "run of the fit (starts, Jacobians, profiles); \"in runs\" is the time inside them "
            "in the serial fit. The two fits give the same values bit for bit. The speed-up "
            "is bounded by the fit's serial part: each trial point of the optimiser is one "
            "run, and only the 2n runs of a Jacobian and the profile points run side by "
            "side.\n\n" + head + "\n" + body + "\n")
    # several starts: one start per worker
    rec = read_record("velocity_step")
    sc = stzfield.load_scene(rec.meta["scene"])
    walls, fits = {}, {}
    for workers in (0, 2):
        t0 = time.perf_counter()
        fits[workers] = fit(sc, rec, FREE["velocity_step"], starts=4, workers=workers,
                            profile_points=0)
        walls[workers] = time.perf_counter() - t0
    assert (fits[2].x == fits[0].x).all(), "parallel and serial fits differ"
    text += ("\nSeveral starts (`--starts 4`, no profiles) on `velocity_step`: each start is one "
             "task on a worker, its runs serial there.\n\n| starts | runs | serial wall [s] | "
             "2 Dask workers wall [s] | speed-up |\n|---|---|---|---|---|\n"
             f"| 4 | {fits[0].runs} | {walls[0]:.1f} | {walls[2]:.1f} | "
             f"{walls[0] / walls[2]:.2f} |\n")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
