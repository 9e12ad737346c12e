"""Which initial χ, loading rate and ℓ localize? A map of the shear-band regime.

    python benchmarks/explore_bands.py [--n 128] [--out output/bench/bands.md]

Layer h = 10 mm, p = 40 MPa, ρ = 0, friction noise on, D = ℓ²|γ̇pl|, seeded by a Gaussian
bump of Δχ = 0.002 (width 0.5 mm) at mid-layer. Each run covers twice the elastic loading
time to the paper's first peak (μ ≈ 1.2). Reported: the localization index LI (fraction of
the thickness carrying 90 % of the plastic rate) and the FWHM band width at the moment of
peak slip rate and at the end; a run counts as localized if LI < 0.3 at peak slip rate.
"""

import argparse
import itertools
from pathlib import Path

import numpy as np

import stzfield

H = 0.01


def explore_case(n, chi0, v, ell, out_dir):
    t_load = 1.2 / (109e6 / 40e6 * v / H)
    scene = stzfield.make_scene({
        "loading": {"h": H, "v": v, "duration": 2 * t_load},
        "initial": {"chi": chi0, "profile": "gaussian", "amplitude": 0.002, "center": H / 2,
                    "width": 5e-4},
        "grid": {"n": n}, "effects": {"diffusion": {"enabled": True, "length": ell}},
        "solver": {"rtol": 1e-6}}, name=f"band_{chi0}_{v}_{ell}")
    d = stzfield.read_output(stzfield.run(scene, out_dir / f"{scene.name}.h5", progress=False, overwrite=True))
    j = int(np.argmax(d["slip_rate"]))
    return dict(chi0=chi0, v=v, ell=ell, li_peak=d["localization_index"][j],
                width_peak=d["band_width"][j], li_end=d["localization_index"][-1],
                width_end=d["band_width"][-1], vmax=d["slip_rate"][j])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--out", default="output/bench/bands.md")
    args = ap.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = [explore_case(args.n, *c, out.parent) for c in itertools.product(
        (0.12, 0.18, 0.24, 0.30), (0.3, 1.0, 3.0), (1.75e-4, 3.5e-4, 7e-4))]
    lines = [f"N = {args.n}, h = {H} m; widths in mm",
             "", "| χ(0) | v [m/s] | ℓ [m] | LI at peak rate | width at peak [mm] | LI end "
             "| width end [mm] | peak slip rate [m/s] | localized |", "|" + "---|" * 9]
    for r in rows:
        lines.append(f"| {r['chi0']} | {r['v']} | {r['ell']:.3g} | {r['li_peak']:.3f} | "
                     f"{r['width_peak'] * 1e3:.3f} | {r['li_end']:.3f} | {r['width_end'] * 1e3:.3f} "
                     f"| {r['vmax']:.3g} | {'yes' if r['li_peak'] < 0.3 else 'no'} |")
    text = "\n".join(lines)
    out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
