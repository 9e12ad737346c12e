"""Grid convergence of the seeded shear band (scenarios/shear_band_seeded.toml).

    OPENBLAS_NUM_THREADS=1 python benchmarks/grid_convergence.py [--ns 64,128,256,512,1024]
        [--duration 0.006] [--plot output/bench/grid_convergence.png]

For each N: wall time, the first stress peak μ_peak and its time, and at fixed times
during and after the first event (taken by a py-pde tracker from the integrator's
continuous extension, so every N is compared at the same instants) the band width (FWHM
of γ̇pl) and μ. Differences between successive levels d_N = |q_N - q_2N| give the observed
order p = log2(d_N / d_2N).
"""

import argparse
import time
from pathlib import Path

import numpy as np

import pde
from pde.trackers.interrupts import FixedInterrupts

import stzfield
from stzfield.diagnostics import localization
from stzfield.run import build_model

T_FIX = (4.43e-3, 4.5e-3, 5.0e-3)  # s: during the first event, just after, well after
QUANTITIES = ("t_peak", "mu_peak", "width_4.43ms", "width_4.5ms", "width_5ms", "mu_5ms")


def measure(n, duration, out_dir):
    scene = stzfield.load_scene("scenarios/shear_band_seeded.toml",
                                [("grid.n", n), ("loading.duration", duration),
                                 ("solver.rtol", 1e-8), ("solver.atol", 1e-11)])
    model = build_model(scene)
    fixed = []
    tracker = pde.trackers.CallbackTracker(
        lambda state, t: fixed.append((state[1].data[0], localization(
            model.plastic_rate(np.r_[state[0].data, state[1].data[0], 0.0]), model.h)[1])),
        interrupts=FixedInterrupts(list(T_FIX)))
    t0 = time.perf_counter()
    d = stzfield.read_output(stzfield.run(scene, out_dir / f"conv_{n}.h5", progress=False,
                                          trackers=[tracker]))
    wall = time.perf_counter() - t0
    i = int(np.argmax(d["mu"]))
    return {"n": n, "wall": wall, "t_peak": d["t"][i], "mu_peak": d["mu"][i],
            "width_4.43ms": fixed[0][1], "width_4.5ms": fixed[1][1], "width_5ms": fixed[2][1],
            "mu_5ms": fixed[2][0], "steps": d["attrs"]["solver_steps"]}


def observed_orders(rows, key):
    q = np.array([r[key] for r in rows])
    diff = np.abs(np.diff(q))
    with np.errstate(divide="ignore", invalid="ignore"):
        return diff, np.log2(diff[:-1] / diff[1:])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default="64,128,256,512,1024")
    ap.add_argument("--duration", type=float, default=0.006)
    ap.add_argument("--plot", default="output/bench/grid_convergence.png")
    args = ap.parse_args()
    out_dir = Path(args.plot).parent
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [measure(int(n), args.duration, out_dir) for n in args.ns.split(",")]
    print("| N | wall [s] | steps | " + " | ".join(QUANTITIES) + " |")
    print("|---|---|---|" + "---|" * len(QUANTITIES))
    for r in rows:
        print(f"| {r['n']} | {r['wall']:.2f} | {r['steps']} | "
              + " | ".join(f"{r[q]:.8g}" for q in QUANTITIES) + " |")
    print("\nobserved order p = log2(|q_N - q_2N| / |q_2N - q_4N|):\n")
    print("| quantity | " + " | ".join(f"N={r['n']}" for r in rows[:-2]) + " |")
    print("|---|" + "---|" * (len(rows) - 2))
    for key in QUANTITIES:
        _, p = observed_orders(rows, key)
        print(f"| {key} | " + " | ".join(f"{x:.2f}" for x in p) + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ns = np.array([r["n"] for r in rows])
    for key in QUANTITIES:
        diff, _ = observed_orders(rows, key)
        scale = abs(rows[-1][key])
        ax.loglog(ns[:-1], diff / scale, "o-", label=key)
    ax.loglog(ns[:-1], (ns[:-1] / ns[0]) ** -2.0 * 1e-2, "k:", label="slope -2")
    ax.set(xlabel="N", ylabel="|q_N - q_2N| / |q_finest|", title="seeded shear band")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=110)


if __name__ == "__main__":
    main()
