"""Soak: many runs back to back (and a sweep) in one process; memory must not grow.

    python benchmarks/soak.py [--runs 200] [--plot output/bench/soak.png]

Prints the resident set size (VmRSS) after every tenth run and the growth between the
first and the last tenth of the runs.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import stzfield
from stzfield.sweep import sweep


def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


SCENES = [
    {"loading": {"duration": 0.006}},
    {"loading": {"duration": 0.006}, "effects": {"vibration": {"enabled": True, "rho": 5e-4}}},
    {"loading": {"duration": 0.005}, "grid": {"n": 32},
     "initial": {"profile": "gaussian", "amplitude": 0.002, "width": 1e-4},
     "effects": {"diffusion": {"enabled": True, "length": 3e-5}}},
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--plot", default="output/bench/soak.png")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="stz-soak-"))
    mem, t0 = [], time.perf_counter()
    for k in range(args.runs):
        scene = stzfield.make_scene(SCENES[k % len(SCENES)], name=f"soak{k}")
        stzfield.run(scene, tmp / "soak.h5", progress=False, overwrite=True)
        mem.append(rss_mb())
        if k % 10 == 0:
            print(f"run {k:4d}  RSS {mem[-1]:7.1f} MB  {time.perf_counter() - t0:6.1f} s")
    base = stzfield.make_scene(SCENES[0], name="soak_sweep")
    sweep(base, {"initial.chi": list(np.linspace(0.16, 0.2, 6))}, tmp / "sweep", progress=False)
    mem.append(rss_mb())
    tenth = max(1, args.runs // 10)
    first, last = np.mean(mem[tenth:2 * tenth]), np.mean(mem[-tenth - 1:-1])
    print(f"\n{args.runs} runs + a 6-case sweep: RSS {first:.1f} MB (2nd tenth) -> {last:.1f} MB "
          f"(last tenth), after the sweep {mem[-1]:.1f} MB; growth {last - first:+.1f} MB")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(np.arange(len(mem) - 1), mem[:-1], lw=1)
    ax.set(xlabel="run", ylabel="RSS [MB]", title="soak: memory over back-to-back runs")
    Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=100)


if __name__ == "__main__":
    main()
