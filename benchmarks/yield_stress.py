"""The yield stress μ_y(χ) of the STZ model at ρ = 0, and where it is lowest.

    python benchmarks/yield_stress.py [--scene shear_band_seeded] [--out docs/bench/yield_stress.md]

μ_y is the μ at which (μ/μ0) tanh(ε0μ/(εZχ)) = 1, μ0 = μ1 + μ2 e^{1/χ} (eq. A12 of Lieou,
Elbanna & Carlson 2016): below it a cell is jammed (γ̇pl = 0 exactly), above it flows.
Solved here by root bracketing from the scene's material keys, independently of the
package's kernels, and checked against them: ``laws.plastic_rate`` must give γ̇pl = 0 at
μ_y (1 − 1e-9) and γ̇pl > 0 at μ_y (1 + 1e-9). Prints μ_y on a grid of χ and its minimum.
"""

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import brentq, minimize_scalar

import stzfield
from stzfield.laws import plastic_rate
from stzfield.runner import build_model

CHIS = (0.12, 0.18, 0.24, 0.3, 0.4, 0.45, 0.5, 0.6, 0.8, 1.0, 1.5, 2.0, 2.7, 3.1)


def yield_stress(chi, mu1, mu2, eps0, epsZ):
    """μ_y(χ) of (A12) by Brent's method (the left side rises monotonically in μ > 0)."""
    mu0 = mu1 + mu2 * np.exp(1.0 / chi)
    return brentq(lambda m: m / mu0 * np.tanh(eps0 * m / (epsZ * chi)) - 1.0, 1e-9, 1e3,
                  xtol=1e-15, rtol=1e-15)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_seeded")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    try:
        scene = stzfield.load_scene(args.scene)
    except stzfield.errors.SceneError as err:
        raise SystemExit(str(err)) from None
    mat = [scene[f"material.{k}"] for k in ("mu1", "mu2", "eps0", "epsZ")]
    P = build_model(scene).P
    lines = ["| χ | μ_y | package's γ̇pl at μ_y(1 − 1e-9) | at μ_y(1 + 1e-9) [1/s] |",
             "|---|---|---|---|"]
    for chi in CHIS:
        my = yield_stress(chi, *mat)
        below = plastic_rate(my * (1 - 1e-9), chi, 0.0, P)[0]
        above = plastic_rate(my * (1 + 1e-9), chi, 0.0, P)[0]
        if not (below == 0.0 and above > 0.0):
            raise SystemExit(f"χ = {chi}: the package's yield point disagrees "
                             f"(γ̇pl {below:g} below, {above:g} above μ_y = {my:.12g})")
        lines.append(f"| {chi:g} | {my:.4f} | {below:g} | {above:.3g} |")
    best = minimize_scalar(lambda c: yield_stress(c, *mat), bounds=(0.2, 2.0), method="bounded",
                           options={"xatol": 1e-8})
    text = (f"Yield stress of `{args.scene}`'s material at ρ = 0 (`python benchmarks/yield_stress.py`,"
            f" stzfield {stzfield.__version__}); lowest μ_y = {best.fun:.4f} at χ = {best.x:.3f}.\n\n"
            + "\n".join(lines) + "\n")
    print(text)
    if args.out:
        Path(args.out).write_text("# The yield stress μ_y(χ)\n\n" + text)


if __name__ == "__main__":
    main()
