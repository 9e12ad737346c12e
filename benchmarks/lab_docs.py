"""The lab protocols' tables and plots of docs/lab.md, on this version.

    python benchmarks/lab_docs.py [--out output/lab_docs]

Runs each command that docs/lab.md quotes (``stzfield lab ...``, into --out/<name>, emptied
first), then copies each report (.md and .png) to docs/lab/<name>/. A few minutes on 2 cores.
"""

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAND = ["shear_band_seeded", "--set", "grid.n=128", "--set", "loading.stiffness=1.09e11"]
HOLDS = ["--holds", "1e-3,1e-2,1e-1"]
VIBRATED = ["--set", "effects.vibration.enabled=true", "--set", "effects.vibration.rho=1e-3"]
COMMANDS = {  # folder under docs/lab: arguments of stzfield lab
    "steady_homogeneous": ["steady", "lab_velocity_step"],
    "step_homogeneous": ["step", "lab_velocity_step"],
    "step_band_layer": ["step", *BAND, "--to", "3", "--at", "0.006"],
    "shs_homogeneous": ["shs", "lab_velocity_step", *HOLDS, "--reshear", "0.01"],
    "shs_vibrated": ["shs", "lab_velocity_step", *HOLDS, "--reshear", "0.01", *VIBRATED],
    "shs_band_layer": ["shs", *BAND, *HOLDS, "--reshear", "0.006"],
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "output" / "lab_docs"))
    out = Path(ap.parse_args().out).absolute()
    if out.resolve().is_relative_to((ROOT / "docs").resolve()):
        ap.error(f"--out {out}: a scratch folder, emptied per protocol; not under docs/")
    for name, args in COMMANDS.items():
        shutil.rmtree(out / name, ignore_errors=True)  # no run file of another version reused
        cmd = [sys.executable, "-m", "stzfield", "lab", *args, "-o", str(out / name), "--force"]
        print("stzfield lab", " ".join(args), flush=True)
        subprocess.run(cmd, check=True, cwd=ROOT)
        dest = ROOT / "docs" / "lab" / name
        dest.mkdir(parents=True, exist_ok=True)
        for report in (out / name).glob(f"{args[0]}.*"):
            if report.suffix in (".md", ".png"):
                shutil.copy(report, dest / report.name)


if __name__ == "__main__":
    main()
