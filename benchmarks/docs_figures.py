"""Regenerate every picture and table of docs/ that is not the bench's, on this version.

    python benchmarks/docs_figures.py [--out output/docs]

Runs the shipped scenes and commands the docs quote (into --out, then copies the results into
docs/): the default scene's γ̇pl kymograph (README), the paper's figures and Fig. 5 table
(`stzfield paper`), the Fig. 3 and Fig. 4 comparisons, the shear-band and vibration pictures.
`stzfield bench -o docs/bench` and `python benchmarks/explore_bands.py` regenerate the rest.
"""

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"


def stz(*argv, cwd):
    subprocess.run([sys.executable, "-m", "stzfield", *argv], cwd=cwd, check=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="output/docs")
    out = Path(ap.parse_args().out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    stz("run", "--quiet", "--force", "-o", str(out / "default.h5"), "--plot", cwd=out)
    shutil.copy(out / "default_gamma_pl.png", IMG / "default_gamma_pl.png")
    stz("paper", "-o", str(out / "paper"), cwd=out)
    (IMG / "paper").mkdir(exist_ok=True)
    for name in ("fig1.png", "fig3.png", "fig4.png", "fig5.png"):
        shutil.copy(out / "paper" / name, IMG / "paper" / name)
    shutil.copy(out / "paper" / "fig5.md", ROOT / "docs" / "fig5.md")
    runs = {}
    for scene in ("paper_fig3_p45", "paper_fig3_p50", "paper_fig4_unvibrated", "paper_fig4_vibrated",
                  "shear_band_seeded", "shear_band_loose_homogeneous", "vibration_uniform",
                  "vibration_bottom_L0.05mm", "vibration_bottom_L0.2mm", "vibration_bottom_L1.0mm",
                  "vibration_both_walls_L0.2mm"):
        runs[scene] = out / f"{scene}.h5"
        stz("run", "--quiet", "--force", scene, "-o", str(runs[scene]), "--plot", cwd=out)
    stz("plot", str(runs["paper_fig3_p45"]), str(runs["paper_fig3_p50"]), "--compare",
        str(out / "paper_fig3.png"), cwd=out)
    stz("plot", str(runs["paper_fig4_unvibrated"]), str(runs["paper_fig4_vibrated"]), "--compare",
        str(out / "paper_fig4.png"), cwd=out)
    stz("plot", *(str(runs[s]) for s in runs if s.startswith("vibration_")), "--compare",
        str(out / "vibration_attenuated.png"), cwd=out)
    for name in ("paper_fig3.png", "paper_fig4.png", "vibration_attenuated.png",
                 "shear_band_seeded_gamma_pl.png", "shear_band_seeded_chi.png",
                 "shear_band_seeded_localization.png", "shear_band_loose_homogeneous_gamma_pl.png",
                 "vibration_bottom_L0.2mm_gamma_pl.png", "vibration_bottom_L0.2mm_rho.png"):
        shutil.copy(out / name, IMG / name)
    print(f"docs/img and docs/fig5.md regenerated from {out}\n")
    print_numbers(runs)


def print_numbers(runs):
    """The numbers docs/vibration.md and docs/shear_bands.md quote, as markdown."""
    import numpy as np

    import stzfield
    from stzfield.diagnostics import stress_events

    print("| scene | first stress peak | peak slip rate | localization index at peak rate "
          "| stress peaks |")
    print("|---|---|---|---|---|")
    for scene in ("paper_fig4_unvibrated", "vibration_uniform", "vibration_bottom_L1.0mm",
                  "vibration_bottom_L0.2mm", "vibration_bottom_L0.05mm",
                  "vibration_both_walls_L0.2mm"):
        d = stzfield.read_output(runs[scene])
        p = stzfield.output.stored_scene(runs[scene], d["attrs"]["scene"])["loading.p"]
        peaks, mins = stress_events(d["t"], d["mu"])
        a, b = peaks[0], mins[0]
        j = a + int(np.argmax(d["slip_rate"][a:b + 1]))
        print(f"| {scene} | {d['t'][a] * 1e3:.4g} ms, {d['mu'][a] * p / 1e6:.3g} MPa | "
              f"{d['slip_rate'][j]:.3g} m/s | {d['localization_index'][j]:.2f} | {peaks.size} |")
    d = stzfield.read_output(runs["shear_band_seeded"])
    j = int(np.argmax(d["slip_rate"]))
    dz = d["z"][1] - d["z"][0]
    print(f"\nshear_band_seeded: band width at peak slip rate {d['band_width'][j] * 1e3:.3g} mm "
          f"({d['band_width'][j] / dz:.0f} cells), peak slip rate {d['slip_rate'][j]:.4g} m/s at "
          f"t = {d['t'][j] * 1e3:.4g} ms")


if __name__ == "__main__":
    main()
