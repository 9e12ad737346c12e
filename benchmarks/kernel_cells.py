"""Cost of the local χ kernel per cell, over the cells of a real run: jammed against flowing.

    python benchmarks/kernel_cells.py [--scene shear_band_h1mm] [--repeat 20]

Runs the scene (rodas4, its own settings), takes every cell of every stored sample as a
(μ, χ, ρ) triple, splits them into jammed (γ̇pl = 0 at ρ = 0) and flowing cells, and times
``terms.local_rate`` (the rate and its derivatives, what the Jacobian of every step
evaluates) over each set in a compiled loop. Two toy loops give the scale: two exp and a
tanh per cell, and the transcendental calls of a flowing cell (three exp, a tanh, a sqrt,
two log). Prints nanoseconds per cell, the median of --repeat timings.
"""

import argparse
import math
import tempfile
import time
from pathlib import Path

import numba as nb
import numpy as np

import stzfield
from stzfield.runner import build_model
from stzfield.terms import local_rate


@nb.njit(cache=True)
def _rates(mu, chi, rho, P, effects, out):
    for i in range(chi.size):
        r = local_rate(mu[i], chi[i], rho[i], 0.0, P, effects)
        out[i] = r[0] + r[1] + r[2] + r[3]
    return out


@nb.njit(cache=True)
def _toy_small(mu, chi, out):
    for i in range(chi.size):
        out[i] = math.exp(-1.0 / chi[i]) * math.tanh(mu[i] / chi[i]) + math.exp(mu[i] * chi[i])
    return out


@nb.njit(cache=True)
def _toy_full(mu, chi, out):
    for i in range(chi.size):
        c, m = chi[i], mu[i]
        out[i] = (math.exp(-1.0 / c) * math.tanh(m / c) + math.exp(m * c) + math.exp(-c)
                  + math.sqrt(1.0 + m * m) + math.log(1.0 + c) + math.log(2.0 + m))
    return out


def _clock(fn, n, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e9 * float(np.median(times)) / n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_h1mm")
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    scene = stzfield.load_scene(args.scene)
    with tempfile.TemporaryDirectory() as tmp:
        d = stzfield.read_output(stzfield.run(scene, Path(tmp) / "run.h5", progress=False))
    model = build_model(scene)
    chi = d["chi"].ravel()
    mu = np.repeat(d["mu"], d["chi"].shape[1])
    rho = (d["rho_factor"][:, None] * d["rho_profile"][None, :]).ravel()
    gpl = d["gamma_pl"].ravel()
    jammed = (gpl == 0.0) & (rho <= 0.0)
    rows = []
    for name, sel in (("jammed", jammed), ("flowing", ~jammed), ("all", np.ones_like(jammed))):
        m, c, r = (np.ascontiguousarray(x[sel]) for x in (mu, chi, rho))
        out = np.empty(c.size)
        if c.size == 0:
            continue
        ns = _clock(lambda: _rates(m, c, r, model.P, model.effects, out), c.size, args.repeat)
        rows.append((name, c.size, ns))
    m, c = np.ascontiguousarray(mu), np.ascontiguousarray(chi)
    out = np.empty(c.size)
    toys = [("toy: 2 exp + tanh", _clock(lambda: _toy_small(m, c, out), c.size, args.repeat)),
            ("toy: 3 exp, tanh, sqrt, 2 log", _clock(lambda: _toy_full(m, c, out), c.size, args.repeat))]
    print(f"scene {args.scene}: {d['t'].size} samples x {d['chi'].shape[1]} cells, "
          f"{100 * jammed.mean():.0f} % jammed; stzfield {stzfield.__version__}\n")
    print("| cells | count | local_rate [ns/cell] |\n|---|---|---|")
    for name, count, ns in rows:
        print(f"| {name} | {count} | {ns:.1f} |")
    for name, ns in toys:
        print(f"| {name} | {c.size} | {ns:.1f} |")


if __name__ == "__main__":
    main()
