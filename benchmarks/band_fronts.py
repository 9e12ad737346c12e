"""What the seeded band does after its first event, at several resolutions: the χ≈3 core and
the on/off "flicker" of the outer shell. Reads the runs of benchmarks/band_convergence.py.

    python benchmarks/band_fronts.py [--runs output/bench/band_convergence] [--out docs/img/band_fronts.png]
        [--table docs/bench/band_fronts.md]

Prints, per grid: the largest χ of the core (|z - h/2| < 0.1 mm), χ there at 7 ms, how many
times the outer shell started to flow between 4.5 and 7.5 ms (before the bands meet;
``shell_flows``), the plastic strain the shell took in a slab it keeps (z = 6.5–6.8 mm, which
the later bands never reach) over 5–7.5 ms (``shell_strain``; and in a slab on the band's path,
z = 5.8–6.1 mm), the range of μ over 5–7.5 ms, the shell's χ there (its mean over the slab at
5 and 7.5 ms) with its yield stress μ_y (yield_stress.py), and the rejected steps (also written
to --table). Plots the γ̇pl kymograph at the coarsest and finest grids and the
position of the upper migrating band against time for every grid.
"""

import argparse
from pathlib import Path

import numpy as np

import stzfield
from yield_stress import yield_stress

ROOT = Path(__file__).resolve().parents[1]
GRIDS = ("uniform_128", "uniform_256", "uniform_512", "uniform_1024", "uniform_2048",
         "refined_256", "refined_512", "refined_1024", "refined_2048")
WINDOW = (4.5e-3, 8.0e-3)  # drawn
COUNTED = (4.5e-3, 7.5e-3)  # shell pulses counted: before the bands meet
REACH = 4e-4  # m: a band reaching this far beyond its peak has set the shell flowing
SHELL_ZONE = (6.5e-3, 6.8e-3)  # m: inside the first event's band, outside the later bands' path
BAND_ZONE = (5.8e-3, 6.1e-3)  # m: a slab on the upper band's path, for comparison
STRAIN_WINDOW = (5e-3, 7.5e-3)  # s


def load(folder, grid):
    path = Path(folder) / f"shear_band_seeded__{grid}_1e-08.h5"
    return stzfield.read_output(path) if path.exists() else None


def shell_flows(g, z, h, reach=REACH):
    """Per sample (rows of |γ̇pl|): does the shell flow? In each half of the layer, the band
    is the contiguous flowing run around the half's largest |γ̇pl|; the shell flows when
    that run reaches farther than ``reach`` [m] beyond the peak towards the wall (the
    band alone reaches 0.16–0.18 mm, a flowing shell 1–1.6 mm)."""
    out = np.zeros(g.shape[0], bool)
    for half in (np.flatnonzero(z > h / 2), np.flatnonzero(z <= h / 2)[::-1]):  # mid → wall
        zh = z[half]
        for k, row in enumerate(g[:, half]):
            peak = int(np.argmax(row))
            if row[peak] == 0.0:
                continue
            gap = np.flatnonzero(row[peak:] == 0.0)
            edge = peak + gap[0] - 1 if gap.size else row.size - 1
            out[k] |= abs(zh[edge] - zh[peak]) > reach
    return out


def shell_strain(d, zone=SHELL_ZONE, window=STRAIN_WINDOW):
    """Plastic strain taken by the slab ``zone`` [m] over ``window`` [s]: the cell-width
    weighted mean γ̇pl of the slab, integrated over the samples (trapezoids)."""
    t, z, dz = d["t"], d["z"], d["dz"]
    cells = (z > zone[0]) & (z < zone[1])
    rate = (d["gamma_pl"][:, cells] * dz[cells]).sum(axis=1) / dz[cells].sum()
    w = (t >= window[0]) & (t <= window[1])
    return float(np.trapezoid(rate[w], t[w]))


def summary(d, material, h=0.01):
    t, g, c, z = d["t"], np.abs(d["gamma_pl"]), d["chi"], d["z"]
    sliding = (t >= STRAIN_WINDOW[0]) & (t <= STRAIN_WINDOW[1])
    slab = (z > SHELL_ZONE[0]) & (z < SHELL_ZONE[1])
    shell_chi = [float(c[np.argmin(abs(t - s)), slab].mean()) for s in STRAIN_WINDOW]
    w = (t > COUNTED[0]) & (t < COUNTED[1])
    shell = shell_flows(g, z, h)
    core = c[:, np.abs(z - h / 2) < 1e-4].mean(axis=1)
    upper = z > h / 2
    band = np.where(g[:, upper].max(axis=1) > 0, z[upper][np.argmax(g[:, upper], axis=1)], np.nan)
    return {"switches": int(np.sum(np.diff(shell[w].astype(int)) > 0)),
            "core_max": float(core.max()), "core_7ms": float(core[np.argmin(abs(t - 7e-3))]),
            "rejected": int(d["attrs"]["solver_rejected"]), "band": band,
            "shell_strain": shell_strain(d), "band_strain": shell_strain(d, BAND_ZONE),
            "mu": (float(d["mu"][sliding].min()), float(d["mu"][sliding].max())),
            "shell_chi": shell_chi, "shell_yield": [yield_stress(x, *material) for x in shell_chi]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=str(ROOT / "output" / "bench" / "band_convergence"))
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "band_fronts.png"))
    ap.add_argument("--table", default=str(ROOT / "docs" / "bench" / "band_fronts.md"))
    args = ap.parse_args()
    runs = {g: d for g in GRIDS if (d := load(args.runs, g)) is not None}
    if not runs:
        raise SystemExit(f"no runs of shear_band_seeded in {args.runs}: run "
                         "`python benchmarks/band_convergence.py --scenes shear_band_seeded` first")
    scene = stzfield.load_scene("shear_band_seeded")
    material = [scene[f"material.{k}"] for k in ("mu1", "mu2", "eps0", "epsZ")]
    lines = ["| grid | N | core χ max | core χ at 7 ms | shell pulses 4.5–7.5 ms | "
             "plastic strain 5–7.5 ms: shell, z 6.5–6.8 mm | band path, z 5.8–6.1 mm | "
             "μ 5–7.5 ms | shell χ at 5, 7.5 ms | its μ_y | rejected steps |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    stats = {}
    for g, d in runs.items():
        s = stats[g] = summary(d, material)
        kind, n = g.split("_")
        lines.append(f"| {kind} | {n} | {s['core_max']:.4f} | {s['core_7ms']:.4f} | "
                     f"{s['switches']} | {s['shell_strain']:.3g} | {s['band_strain']:.3g} | "
                     f"{s['mu'][0]:.5f}–{s['mu'][1]:.5f} | "
                     f"{s['shell_chi'][0]:.4f}, {s['shell_chi'][1]:.4f} | "
                     f"{s['shell_yield'][0]:.5f}, {s['shell_yield'][1]:.5f} | {s['rejected']} |")
    print("\n".join(lines))
    Path(args.table).write_text(
        "# The seeded band after its first event\n\nGenerated by `python benchmarks/band_fronts.py` "
        f"on stzfield {stzfield.__version__} from the runs of `python benchmarks/band_convergence.py`."
        "\n\n" + "\n".join(lines) + "\n")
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
