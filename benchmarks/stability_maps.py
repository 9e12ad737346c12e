"""The stability maps of docs/lab.md: the paper's homogeneous layer without and with
vibration, and a layer that forms shear bands, each checked by simulation.

    python benchmarks/stability_maps.py [--quick]

Runs ``stzfield stability ... --check`` for each map (sweeps under output/stability_maps/)
and copies each report (stability.md, .csv, .png) to docs/stability/<map>/. About 7 min
on 2 cores (``--quick``: coarse maps, a few minutes, written under output/ only).
"""

import shutil
import subprocess
import sys
from pathlib import Path

MAPS = {  # name: arguments of stzfield stability
    "homogeneous": ["paper_fig4_unvibrated", "--v", "0.01:3:14", "--k", "2e10:1e12:10"],
    "vibrated": ["paper_fig4_vibrated", "--rho", "1e-3", "--v", "0.01:3:14",
                 "--k", "2e10:1e12:10"],
    "pressure": ["paper_fig4_unvibrated", "--v", "0.01:3:14", "--p", "1e7:1e8:10"],
    "band_layer": ["shear_band_seeded", "--set", "grid.n=64", "--v", "0.1:10:9",
                   "--k", "2e9:1e11:7"],
}


def main():
    quick = "--quick" in sys.argv
    root = Path(__file__).resolve().parents[1]
    for name, args in MAPS.items():
        out = Path("output") / "stability_maps" / name
        if quick:
            args = [a if not (":" in a and a[0].isdigit()) else ":".join(a.split(":")[:2] + ["4"])
                    for a in args]
        cmd = ["stzfield", "stability", *args, "--check", "--quiet", "--force", "-o", str(out)]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=root)
        if not quick:
            dest = root / "docs" / "stability" / name
            dest.mkdir(parents=True, exist_ok=True)
            for f in ("stability.md", "stability.csv", "stability.png"):
                shutil.copy(root / out / f, dest / f)


if __name__ == "__main__":
    main()
