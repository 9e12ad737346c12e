"""What the seeded band does after its first event, at several resolutions: the χ≈3 core and
the on/off "flicker" of the outer shell. Reads the runs of benchmarks/band_convergence.py.

    python benchmarks/band_fronts.py [--runs output/bench/band_convergence] [--out docs/img/band_fronts.png]

Prints, per grid: the largest χ of the core (|z - h/2| < 0.1 mm), χ there at 7 ms, how many
times the outer shell (flowing cells farther than 0.5 mm from mid-layer) switched on or off
between 4.5 and 8 ms, and the rejected steps. Plots the γ̇pl kymograph at the coarsest
and finest grids and the position of the upper migrating band against time for every grid.
"""

import argparse
from pathlib import Path

import numpy as np

import stzfield

ROOT = Path(__file__).resolve().parents[1]
GRIDS = ("uniform_128", "uniform_256", "uniform_512", "uniform_1024", "uniform_2048",
         "refined_256", "refined_512", "refined_1024", "refined_2048")
WINDOW = (4.5e-3, 8.0e-3)


def load(folder, grid):
    path = Path(folder) / f"shear_band_seeded__{grid}_1e-08.h5"
    return stzfield.read_output(path) if path.exists() else None


def summary(d, h=0.01):
    t, g, c, z = d["t"], np.abs(d["gamma_pl"]), d["chi"], d["z"]
    w = (t > WINDOW[0]) & (t < WINDOW[1])
    shell = (g[:, np.abs(z - h / 2) > 5e-4] > 0).any(axis=1)
    core = c[:, np.abs(z - h / 2) < 1e-4].mean(axis=1)
    upper = z > h / 2
    band = np.where(g[:, upper].max(axis=1) > 0, z[upper][np.argmax(g[:, upper], axis=1)], np.nan)
    return {"switches": int(np.sum(np.diff(shell[w].astype(int)) != 0)),
            "core_max": float(core.max()), "core_7ms": float(core[np.argmin(abs(t - 7e-3))]),
            "rejected": int(d["attrs"]["solver_rejected"]), "band": band}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=str(ROOT / "output" / "bench" / "band_convergence"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "band_fronts.png"))
    args = ap.parse_args()
    runs = {g: d for g in GRIDS if (d := load(args.runs, g)) is not None}
    print("| grid | N | core χ max | core χ at 7 ms | outer-shell switches 4.5–8 ms | rejected steps |")
    print("|---|---|---|---|---|---|")
    stats = {}
    for g, d in runs.items():
        s = stats[g] = summary(d)
        kind, n = g.split("_")
        print(f"| {kind} | {n} | {s['core_max']:.4f} | {s['core_7ms']:.4f} | {s['switches']} | "
              f"{s['rejected']} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    shown = [g for g in ("uniform_128", "refined_2048") if g in runs]
    fig, axs = plt.subplots(1, len(shown) + 1, figsize=(5 * (len(shown) + 1), 4))
    for ax, g in zip(axs, shown):
        d = runs[g]
        keep = (d["t"] > WINDOW[0]) & (d["t"] < WINDOW[1])
        gg = np.abs(d["gamma_pl"][keep])
        top = gg.max()
        mesh = ax.pcolormesh(d["t"][keep] * 1e3, d["z"] * 1e3, np.maximum(gg, top * 1e-8).T,
                             shading="nearest", cmap="magma", norm=LogNorm(top * 1e-8, top))
        ax.set(title=f"|γ̇pl|, {g.replace('_', ' N = ')}", xlabel="time [ms]", ylabel="z [mm]",
               ylim=(2.5, 7.5))
        fig.colorbar(mesh, ax=ax, label="|γ̇pl| [1/s]")
    ax = axs[-1]
    for g, d in runs.items():
        keep = (d["t"] > WINDOW[0]) & (d["t"] < WINDOW[1])
        ax.plot(d["t"][keep] * 1e3, stats[g]["band"][keep] * 1e3, lw=0.8,
                ls="-" if g.startswith("refined") else "--", label=g.replace("_", " N = "))
    ax.set(title="upper band: z of the largest |γ̇pl| above h/2", xlabel="time [ms]",
           ylabel="z [mm]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
