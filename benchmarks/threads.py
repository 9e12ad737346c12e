"""CVODE's OpenMP threads, as a user meets them: ``stzfield run`` with OMP_NUM_THREADS unset,
set to 1, and set to the number of cores (what the OpenMP runtime takes where nothing sets
it), on an idle machine and beside one busy process.

    python benchmarks/threads.py [--repeat 3] [--scene shear_band_h1mm] [--n 256]
                                 [--duration 6e-3] [--methods cvode-sparse,cvode]

Each case is a whole ``stzfield run`` process (``--set solver.method=...``); the table gives
the median over --repeat of the solver's wall time that the output file records
(``solver_wall_time``, the integration) and of the whole process. The cases run in turns.
"Busy" is one other process spinning on a core for the whole measurement. scikit-sundae
bundles an OpenMP runtime whose idle threads spin; stzfield sets OMP_NUM_THREADS=1 where it
is unset before scikit-sundae loads (``stzfield.integrators.cvode``), so "unset" should
match "1".
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py

SPIN = "import time\nwhile True:\n    pass\n"


def run_once(argv, env, out):
    t0 = time.perf_counter()
    subprocess.run(argv, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    with h5py.File(out, "r") as f:
        return float(f.attrs["solver_wall_time"]), wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scene", default="shear_band_h1mm")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--duration", type=float, default=6e-3)
    ap.add_argument("--methods", default="cvode-sparse,cvode")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    settings = {"unset": None, "1": "1", str(cores): str(cores)}
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "t.h5")

        def argv(method):
            return [sys.executable, "-m", "stzfield", "run", args.scene, "--set",
                    f"solver.method={method}", "--set", f"grid.n={args.n}", "--set",
                    f"loading.duration={args.duration!r}", "-o", out, "--force", "--quiet"]

        def env(value):
            e = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
            if value is not None:
                e["OMP_NUM_THREADS"] = value
            return e

        methods = args.methods.split(",")
        run_once(argv(methods[0]), env("1"), out)  # warm the kernel cache
        for load in ("idle", "busy"):
            spin = subprocess.Popen([sys.executable, "-c", SPIN]) if load == "busy" else None
            try:
                for _ in range(args.repeat):
                    for method in methods:
                        for name, value in settings.items():
                            rows.setdefault((load, method, name), []).append(
                                run_once(argv(method), env(value), out))
            finally:
                if spin is not None:
                    spin.kill()
                    spin.wait()
    print(f"{args.scene}, N = {args.n}, {args.duration * 1e3:g} ms, {cores} cores, medians of "
          f"{args.repeat}\n")
    print("| machine | method | OMP_NUM_THREADS | integration [s] | whole process [s] |\n"
          "|---|---|---|---|---|")
    for (load, method, name), runs in rows.items():
        integ = statistics.median(r[0] for r in runs)
        whole = statistics.median(r[1] for r in runs)
        print(f"| {load} | {method} | {name} | {integ:.2f} | {whole:.2f} |")


if __name__ == "__main__":
    main()
