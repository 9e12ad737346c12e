"""Start-up cost of a whole run, as a user meets it: one process per run.

    python benchmarks/startup.py [--repeat 5]

Times (medians of --repeat processes, warm numba cache): ``import stzfield``; a whole
``stzfield run`` of the homogeneous paper scene (N = 1, 20 ms, rtol 1e-7) including
interpreter start, imports, kernel loading, integration and the output file; and, for
scale, a plain scipy script that solves the same two ODEs with LSODA at the same
tolerance and does nothing else (no file, no checks); and the same run with numba's BLAS
probe importing the whole of scipy.linalg (``_cache.load_cython_blas_alone`` switched off, as
before it was added); and the same run ending through the interpreter's teardown
(``cli._nothing_left_open`` switched off, as before the command left with ``os._exit``),
also with ``gc.freeze()`` called by an exit handler (what a Python script can do); and the
same run with Python's cyclic garbage collector on from the start
(``cli._quiet_collector`` switched off). The processes are run in turns, --repeat rounds, with Python's
bytecode cache on (``PYTHONDONTWRITEBYTECODE`` removed from their environment, as a user's
pip-installed package has its bytecode). Prints a table.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCIPY = """
import math
from scipy.integrate import solve_ivp
# the paper's Table 1 at p = 40 MPa, v = 0.1 m/s, h = 1 mm, rho = 0 (eqs. 1-6, A12, C1-C2)
import sys; sys.path.insert(0, {tests!r})
import reference
f = lambda t, y: reference.rates(y[0], y[1], 0.1, 40e6, 1e-3, 0.0, 0.25)[:2]
sol = solve_ivp(f, (0, 0.02), [0.001, 0.18], method="LSODA", rtol=1e-7, atol=1e-10)
assert sol.success
"""


ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


VARIANT = """
import atexit, gc, sys
sys.argv = ["stzfield", *{args!r}]
import stzfield._cache as cache
import stzfield.cli as cli
{patch}
cli.console()
"""  # the command with one of its start-up or exit shortcuts switched off


def clock(commands, repeat):
    """Median wall time of each command (name: argv), the commands run in turns."""
    walls = {name: [] for name in commands}
    for _ in range(repeat):
        for name, argv in commands.items():
            t0 = time.perf_counter()
            subprocess.run(argv, check=True, capture_output=True, env=ENV)
            walls[name].append(time.perf_counter() - t0)
    return {name: statistics.median(w) for name, w in walls.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    tests = str(Path(__file__).resolve().parents[1] / "tests")
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "h.h5")
        run = [py, "-m", "stzfield", "run", "paper_fig4_unvibrated", "-o", out, "--force",
               "--quiet"]
        subprocess.run(run, check=True, capture_output=True, env=ENV)  # warm both caches

        def variant(patch):
            return [py, "-c", VARIANT.format(args=run[3:], patch=patch)]

        rows = clock({
            "python -c pass": [py, "-c", "pass"],
            "import stzfield": [py, "-c", "import stzfield"],
            "stzfield run paper_fig4_unvibrated (whole process)": run,
            "the same, numba's BLAS probe importing all of scipy.linalg":
                variant("cache.load_cython_blas_alone = lambda: None"),
            "the same, with the cyclic collector on from the start":
                variant("cli._quiet_collector = lambda: None"),
            "the same, ending through the interpreter's teardown":
                variant("cli._nothing_left_open = lambda *a: False"),
            "the same, through the teardown after an exit handler calling gc.freeze()":
                variant("cli._nothing_left_open = lambda *a: False\natexit.register(gc.freeze)"),
            "plain scipy LSODA script, same equations": [py, "-c", SCIPY.format(tests=tests)]},
            args.repeat)
    print("| process | wall [s] |\n|---|---|")
    for name, wall in rows.items():
        print(f"| {name} | {wall:.2f} |")


if __name__ == "__main__":
    main()
