"""Cost of the local χ kernel per cell, over the cells of a real run: jammed against flowing.

    python benchmarks/kernel_cells.py [--scene shear_band_h1mm] [--repeat 20]

Runs the scene (rodas4, its own settings), takes every cell of every stored sample as a
(μ, χ, ρ) triple, splits them into jammed (γ̇pl = 0 at ρ = 0) and flowing cells, and times
``terms.local_rate`` (the rate and its derivatives, what the Jacobian of every step
evaluates) over each set in a compiled loop, one cell after the other, and
``terms.local_rates`` (the staged kernel the layer calls) over the same sets, each
sample's cells of the set taken as one layer at that sample's μ. Two toy loops give the scale: two exp and a
tanh per cell, and the transcendental calls of a flowing cell (three exp, a tanh, a sqrt,
two log). Prints nanoseconds per cell (the least of --repeat timings, taken in turns),
with the plastic rate and 1/χ̂ of the flowing cells on their own.

The loops here are compiled on every run, never cached: they inline the package's kernels,
and numba's cache of a file is not invalidated when a function it calls changes (a cached
loop kept timing an old ``local_rate`` at 94 ns per jammed cell against 21 ns).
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
from stzfield.laws import I_TAU, inv_chi_hat, plastic_rate
from stzfield.terms import local_rate, local_rates


@nb.njit
def _rates(mu, chi, rho, P, effects, out):
    for i in range(chi.size):
        r = local_rate(mu[i], chi[i], rho[i], 0.0, P, effects)
        out[i] = r[0] + r[1] + r[2] + r[3]
    return out


@nb.njit
def _layers(mu, chi, rho, start, P, effects, out, icht):
    for s in range(mu.size):
        a, b = start[s], start[s + 1]
        local_rates(mu[s], chi[a:b], rho[a:b], icht[a:b], P, effects, out[:, a:b])
    return out


@nb.njit
def _toy_small(mu, chi, out):
    for i in range(chi.size):
        out[i] = math.exp(-1.0 / chi[i]) * math.tanh(mu[i] / chi[i]) + math.exp(mu[i] * chi[i])
    return out


@nb.njit
def _toy_full(mu, chi, out):
    for i in range(chi.size):
        c, m = chi[i], mu[i]
        out[i] = (math.exp(-1.0 / c) * math.tanh(m / c) + math.exp(m * c) + math.exp(-c)
                  + math.sqrt(1.0 + m * m) + math.log(1.0 + c) + math.log(2.0 + m))
    return out


@nb.njit
def _plastic(mu, chi, rho, P, out):
    for i in range(chi.size):
        r = plastic_rate(mu[i], chi[i], rho[i], P)
        out[i] = r[0] + r[1] + r[2]
    return out


@nb.njit
def _inv_chi_hat(q, P, out):
    for i in range(q.size):
        r = inv_chi_hat(q[i], P)
        out[i] = r[0] + r[1]
    return out


def _clock(tasks, repeat):
    """ns per item of each (name, count, fn): the least of --repeat timings, taken in turns
    so that a slow spell of a shared machine hits every task alike."""
    for _, _, fn in tasks:
        fn()
    best = [math.inf] * len(tasks)
    for _ in range(repeat):
        for k, (_, _, fn) in enumerate(tasks):
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return [(name, n, 1e9 * b / n) for (name, n, _), b in zip(tasks, best)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_h1mm")
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    scene = stzfield.load_scene(args.scene)
    with tempfile.TemporaryDirectory() as tmp:
        d = stzfield.read_output(stzfield.run(scene, Path(tmp) / "run.h5", progress=False))
    model = build_model(scene)
    P = model.P
    chi = d["chi"].ravel()
    mu = np.repeat(d["mu"], d["chi"].shape[1])
    rho = (d["rho_factor"][:, None] * d["rho_profile"][None, :]).ravel()
    gpl = d["gamma_pl"].ravel()
    jammed = (gpl == 0.0) & (rho <= 0.0)
    tasks = []
    per_sample = d["chi"].shape
    for name, sel in (("jammed", jammed), ("flowing", ~jammed), ("all", np.ones_like(jammed))):
        m, c, r = (np.ascontiguousarray(x[sel]) for x in (mu, chi, rho))
        if c.size:
            out = np.empty(c.size)
            tasks.append((f"local_rate, {name} cells", c.size,
                          lambda m=m, c=c, r=r, out=out: _rates(m, c, r, P, model.effects, out)))
            counts = sel.reshape(per_sample).sum(axis=1)
            start = np.concatenate([[0], np.cumsum(counts[counts > 0])])
            mus = np.ascontiguousarray(d["mu"][counts > 0])
            out6, icht = np.empty((6, c.size)), np.zeros(c.size)
            tasks.append((f"local_rates (layers), {name} cells", c.size,
                          lambda mus=mus, c=c, r=r, start=start, out6=out6, icht=icht:
                          _layers(mus, c, r, start, P, model.effects, out6, icht)))
            if name == "flowing":
                q = np.ascontiguousarray(P[I_TAU] * np.abs(gpl[sel]))
                tasks += [("  of which plastic_rate", c.size,
                           lambda m=m, c=c, r=r, out=out: _plastic(m, c, r, P, out)),
                          ("  of which inv_chi_hat (1/χ̂ and its derivative)", c.size,
                           lambda q=q, out=out: _inv_chi_hat(q, P, out))]
    m, c = np.ascontiguousarray(mu), np.ascontiguousarray(chi)
    out = np.empty(c.size)
    tasks += [("toy: 2 exp + tanh", c.size, lambda: _toy_small(m, c, out)),
              ("toy: 3 exp, tanh, sqrt, 2 log", c.size, lambda: _toy_full(m, c, out))]
    rows = _clock(tasks, args.repeat)
    print(f"scene {args.scene}: {d['t'].size} samples x {d['chi'].shape[1]} cells, "
          f"{100 * jammed.mean():.0f} % jammed; stzfield {stzfield.__version__}\n")
    print("| kernel | cells | ns per cell |\n|---|---|---|")
    for name, count, ns in rows:
        print(f"| {name} | {count} | {ns:.1f} |")


if __name__ == "__main__":
    main()
