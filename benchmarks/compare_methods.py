"""Wall time and error of each solver.method on the 20 ms paper scene (N = 1 and N = 64).

    OPENBLAS_NUM_THREADS=1 python benchmarks/compare_methods.py [--plot out.png]

Error: max |μ - μ_ref| over a 2000-point time grid and the first-peak time error,
against scipy Radau at rtol 1e-11 on the same package model. Times exclude
compilation (a warm-up run comes first). Prints a markdown table.
"""

import argparse
import time

import numpy as np

import stzfield
from stzfield.run import build_model, initial_vector
from stzfield.solvers import integrate, make_integrator


def solve(scene, method, rtol):
    model = build_model(scene)
    integ = make_integrator(method, model, 0.0, initial_vector(scene, model),
                            scene["loading.duration"], rtol, rtol * 1e-3)
    ts, ys = [0.0], [integ.y.copy()]
    t0 = time.perf_counter()
    integrate(integ, lambda i: (ts.append(i.t), ys.append(i.y.copy())))
    wall = time.perf_counter() - t0
    return np.array(ts), np.array(ys)[:, model.n], wall, integ.stats


def peak_time(t, mu):
    i = int(np.argmax(mu[: len(mu) // 2 + 1]))
    return t[i]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot")
    args = ap.parse_args()
    rows = []
    for n in (1, 64):
        scene = stzfield.make_scene({"grid": {"n": n}, "loading": {"duration": 0.02}})
        tr, mr, *_ = solve(scene, "radau", 1e-11)
        grid = np.linspace(0, 0.02, 2001)
        ref = np.interp(grid, tr, mr)
        tpk = peak_time(tr, mr)
        for method in ("rodas4", "bdf", "radau"):
            solve(stzfield.make_scene({"grid": {"n": n}, "loading": {"duration": 1e-3}}), method, 1e-4)
            for rtol in (1e-4, 1e-6, 1e-8):
                t, mu, wall, st = solve(scene, method, rtol)
                err = np.max(np.abs(np.interp(grid, t, mu) - ref))
                rows.append((n, method, rtol, wall, err, abs(peak_time(t, mu) - tpk) / tpk,
                             st["steps"], st["nfev"], st["njev"]))
    print("| N | method | rtol | wall [s] | max abs err μ | rel err peak time | steps | nfev | njev |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.0e} | {r[3]:.3f} | {r[4]:.2e} | {r[5]:.1e} | {r[6]} | {r[7]} | {r[8]} |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
        for ax, n in zip(axes, (1, 64)):
            for method in ("rodas4", "bdf", "radau"):
                sel = [r for r in rows if r[0] == n and r[1] == method]
                ax.loglog([r[3] for r in sel], [r[4] for r in sel], "o-", label=method)
            ax.set(title=f"paper scene, N = {n}", xlabel="wall time [s]")
        axes[0].set(ylabel="max |μ - μ_ref|")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)


if __name__ == "__main__":
    main()
