"""Experiment: which discretisation of a shear band converges after the first slip event?

    python benchmarks/band_schemes.py [--scene shear_band_seeded] [--n 128,256,512]
        [--modes 0,1,3,4,5] [--fine-n 1024] [--fine-modes 0,5] [--rtol 1e-8] [--workers 2]
        [--out docs/bench/band_schemes.md]

A prototype right side (not the package's; mode 0 is checked against ``layer.layer_rhs``
to round-off), integrated by scipy's Radau with a finite-difference Jacobian coloured for
the pentadiagonal χ block and the dense μ row (from the per-cell γ̇pl):

- 0: the package's scheme: S(μ, χ_i) and γ̇pl(μ, χ_i) at the cell average, face
  diffusivity D_{i+1/2} = D0 + ℓ²(|γ̇pl_i| + |γ̇pl_{i+1}|)/2.
- 1: front-aware source: the cell averages of S and γ̇pl taken over the linear
  reconstruction χ(z) = χ_i + σ_i (z - z_i), σ_i = (χ_{i+1} - χ_{i-1})/(2Δz) (mirror cells
  at the walls), split at its yield points ((μ/μ0(χ)) tanh(ε0μ/(εZχ)) = 1, bracketed on
  ``SUB`` sub-intervals and bisected) and two-point Gauss on each piece; S is continuous at
  yield, so a cell now switches on smoothly as an edge crosses it. D as in 0.
- 2: as 1, with D_i from the cell-averaged γ̇pl.
- 3: D_{i+1/2} = D0 + ℓ² max(|γ̇pl_i|, |γ̇pl_{i+1}|).
- 4: D_{i+1/2} = D0 + ℓ²|γ̇pl(μ, (χ_i + χ_{i+1})/2)|.
- 5: the Kirchhoff form: F_{i+1/2} = (Φ(χ_{i+1}) - Φ(χ_i))/Δz², Φ(χ; μ) = ∫ D dχ, i.e.
  D_{i+1/2} = D0 + ℓ² × (the mean of |γ̇pl(μ, c)| over c between χ_i and χ_{i+1}, by the
  quadrature of mode 1). μ is uniform across the layer, so ∂zΦ = D ∂zχ wherever χ is
  smooth: the flux of the weak form of ∂z(D ∂zχ), which stays right where χ jumps.

Every mode is consistent and second order on smooth profiles. Event times = the times of
the significant stress peaks (μ̇ = 0 located by scipy's event finder), compared with the
package's run on a refined grid of 2048 cells at the same tolerance (the reference of
``benchmarks/band_convergence.py``). For scenes without vibration or friction noise.
"""

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp

import stzfield
from stzfield.diagnostics import stress_events
from stzfield.laws import I_EPS0, I_EPSZ, I_MU1, I_MU2
from stzfield.layer import C_D0, C_ELL2, C_FLAGS, C_GP, C_H, C_V, layer_rhs
from stzfield.runner import build_model, initial_vector
from stzfield.terms import local_rate

ROOT = Path(__file__).resolve().parents[1]
SUB = 8
NOTE = ("Schemes: see the script's docstring. Walls are those of the scipy prototype (not the "
        "package's cost), two runs at a time. A run with more events than the reference "
        "compares its own second and third events.")
GAUSS = 0.5 / math.sqrt(3.0)


@nb.njit
def _phi(mu, chi, P):
    """(μ/μ0) tanh(ε0μ/(εZχ)) - 1: > 0 where the cell flows at ρ = 0 (A12)."""
    if chi <= 0.0:
        return -1.0
    E = math.exp(-1.0 / chi)
    return mu * E / (P[I_MU1] * E + P[I_MU2]) * math.tanh(P[I_EPS0] / P[I_EPSZ] * mu / chi) - 1.0


@nb.njit
def _piece(mu, cl, cr, a, b, P, effects):
    """∫_a^b (S, γ̇pl)(μ, χ(s)) ds on χ(s) = cl + s (cr - cl), two-point Gauss."""
    m, r = 0.5 * (a + b), (b - a)
    S = g = 0.0
    for x in (m - GAUSS * r, m + GAUSS * r):
        out = local_rate(mu, cl + x * (cr - cl), 0.0, 0.0, P, effects)
        S += 0.5 * r * out[0]
        g += 0.5 * r * out[3]
    return S, g


@nb.njit
def cell_average(mu, cl, cr, P, effects):
    """Average over s ∈ [0, 1] of (S, γ̇pl)(μ, χ(s)): two-point Gauss on each of SUB
    sub-intervals, a sub-interval that holds a yield point split there (bisected to
    round-off)."""
    S = g = 0.0
    flowing = _phi(mu, cl, P) > 0.0
    for k in range(1, SUB + 1):
        a, b = (k - 1) / SUB, k / SUB
        now = _phi(mu, cl + b * (cr - cl), P) > 0.0
        if now != flowing:
            lo, hi = a, b
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                if (_phi(mu, cl + mid * (cr - cl), P) > 0.0) == flowing:
                    lo = mid
                else:
                    hi = mid
                if hi - lo < 1e-15:
                    break
            root = 0.5 * (lo + hi)
            s, q = _piece(mu, cl, cr, a, root, P, effects) if flowing else \
                _piece(mu, cl, cr, root, b, P, effects)
        elif flowing:
            s, q = _piece(mu, cl, cr, a, b, P, effects)
        else:
            s = q = 0.0
        S, g = S + s, g + q
        flowing = now
    return S, g


@nb.njit
def rhs(y, P, C, mode, f, gpl):
    """The prototype right side (module docstring); fills gpl with the cell γ̇pl used for
    ⟨γ̇pl⟩ (and for D in mode 2)."""
    n = y.size - 2
    mu = y[n]
    h = C[C_H]
    effects = int(C[C_FLAGS])
    gmid = np.empty(n)
    for i in range(n):
        out = local_rate(mu, y[i], 0.0, 0.0, P, effects)
        gmid[i] = out[3]
        if mode == 0 or mode >= 3:  # midpoint source
            f[i], gpl[i] = out[0], out[3]
        else:
            left = y[i - 1] if i > 0 else y[i]
            right = y[i + 1] if i < n - 1 else y[i]
            half = 0.25 * (right - left)
            f[i], gpl[i] = cell_average(mu, y[i] - half, y[i] + half, P, effects)
    inv_dz2 = (n / h) ** 2
    D0, ell2 = C[C_D0], C[C_ELL2]
    if effects & 4:
        gd = gpl if mode == 2 else gmid
        for i in range(n - 1):
            if mode == 3:
                Dh = D0 + ell2 * max(abs(gd[i]), abs(gd[i + 1]))
            elif mode == 5:  # ∫ D dχ over [χ_i, χ_{i+1}] / (χ_{i+1} - χ_i): Kirchhoff form
                Dh = D0 + ell2 * abs(cell_average(mu, y[i], y[i + 1], P, effects)[1])
            elif mode == 4:
                Dh = D0 + ell2 * abs(local_rate(mu, 0.5 * (y[i] + y[i + 1]), 0.0, 0.0, P, effects)[3])
            else:
                Dh = D0 + 0.5 * ell2 * (abs(gd[i]) + abs(gd[i + 1]))
            flux = Dh * (y[i + 1] - y[i]) * inv_dz2
            f[i] += flux
            f[i + 1] -= flux
    mean = gpl.sum() / n
    f[n] = C[C_GP] * (C[C_V] / h - mean)
    f[n + 1] = h * mean


class Problem:
    def __init__(self, scene, mode):
        self.model = build_model(scene)
        self.P, self.C = self.model.args[0].copy(), self.model.args[1].copy()
        self.y0 = initial_vector(scene, self.model)
        self.n, self.mode = self.model.n, mode
        self.f, self.g = np.empty(self.n + 2), np.empty(self.n)
        self.nfev = 0

    def __call__(self, t, y):
        self.nfev += 1
        rhs(y, self.P, self.C, self.mode, self.f, self.g)
        return self.f.copy()

    def with_rates(self, y):
        rhs(y, self.P, self.C, self.mode, self.f, self.g)
        return self.f.copy(), self.g.copy()

    def jac(self, t, y):
        """Finite differences, 5 colours on χ (bandwidth 2) plus the μ column; the μ and s
        rows from the per-cell γ̇pl (each cell sees one perturbed column of a colour)."""
        n, m = self.n, self.n + 2
        f0, g0 = self.with_rates(y)
        rows, cols, vals = [], [], []
        dmu_row = np.zeros(m)
        for c in range(5):
            idx = np.arange(c, n, 5)
            dy = 1e-7 * np.maximum(np.abs(y[idx]), 1e-3)
            yp = y.copy()
            yp[idx] += dy
            f1, g1 = self.with_rates(yp)
            owner = np.full(n, -1)
            step = np.zeros(n)
            for k, j in enumerate(idx):
                lo, hi = max(0, j - 2), min(n, j + 3)
                owner[lo:hi] = j
                step[lo:hi] = dy[k]
            i = np.flatnonzero(owner >= 0)
            d = (f1[i] - f0[i]) / step[i]
            rows.append(i), cols.append(owner[i]), vals.append(d)
            dg = (g1 - g0) / np.where(step > 0, step, 1.0)
            np.add.at(dmu_row, owner[i], dg[i])
        self.nfev += 6
        yp = y.copy()
        dmu = 1e-7 * max(abs(y[n]), 1e-3)
        yp[n] += dmu
        f1 = self(t, yp)
        col = (f1 - f0) / dmu
        rows.append(np.arange(m)), cols.append(np.full(m, n)), vals.append(col)
        Gp, h = self.C[C_GP], self.C[C_H]
        rows.append(np.full(n, n)), cols.append(np.arange(n)), vals.append(-Gp / n * dmu_row[:n])
        rows.append(np.full(n, n + 1)), cols.append(np.arange(n)), vals.append(h / n * dmu_row[:n])
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(m, m))


def solve(job):
    scene_name, n, mode, rtol = job
    scene = stzfield.load_scene(scene_name, overrides=[f"grid.n={n}"])
    prob = Problem(scene, mode)
    T = scene["loading.duration"]

    def peak(t, y):
        return prob(t, y)[prob.n]
    peak.direction = -1.0
    t_eval = np.linspace(0.0, T, 4001)
    t0 = time.perf_counter()
    sol = solve_ivp(prob, (0.0, T), prob.y0, method="Radau", jac=prob.jac, rtol=rtol,
                    atol=rtol * 1e-3, t_eval=t_eval, events=peak)
    wall = time.perf_counter() - t0
    te, ye = sol.t_events[0], sol.y_events[0]
    t = np.concatenate([sol.t, te])
    mu = np.concatenate([sol.y[prob.n], ye[:, prob.n] if len(te) else []])
    order = np.argsort(t, kind="stable")
    t, mu = t[order], mu[order]
    peaks, _ = stress_events(t, mu)
    if sol.status != 0:
        raise RuntimeError(f"mode {mode}, N = {n}: {sol.message}")
    return {"scene": scene_name, "n": n, "mode": mode, "rtol": rtol, "wall": wall,
            "nfev": prob.nfev, "times": t[peaks].tolist()}


def check_mode0(scene_name="shear_band_seeded", n=64):
    """Mode 0 equals the package's layer_rhs (uniform grid, ρ = 0) to round-off."""
    scene = stzfield.load_scene(scene_name, overrides=[f"grid.n={n}"])
    prob = Problem(scene, 0)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(5):
        y = prob.y0.copy()
        y[:n] *= 1.0 + 0.5 * rng.random(n)
        y[n] = 0.3 + 0.3 * rng.random()
        f, gpl = np.empty(n + 2), np.empty(n)
        m = prob.model
        layer_rhs(0.0, y, *[a.copy() for a in m.args], f, gpl)
        worst = max(worst, float(np.max(np.abs(prob(0.0, y) - f) / (np.abs(f) + 1e-300 + 1e-12 * np.abs(f).max()))))
    return worst


def reference(scene_name, rtol):
    """Event times of the package's run on the refined 2048-cell grid of band_convergence."""
    import sys
    import tempfile

    sys.path.insert(0, str(Path(__file__).parent))
    from band_convergence import band_scene

    from stzfield.diagnostics import slip_events

    scene = band_scene(scene_name, "refined", 2048, rtol)
    with tempfile.TemporaryDirectory() as tmp:
        d = stzfield.read_output(stzfield.run(scene, Path(tmp) / "ref.h5", progress=False))
    return slip_events(d)["peak_times"][:3].tolist()


def orders(a, b, c, events=3):
    """Observed orders log2(|t_a - t_b| / |t_b - t_c|) of the first event times of three
    runs on grids refined by 2 (strings, "-" where undefined)."""
    ps = []
    for k in range(events):
        try:
            d1 = abs(a["times"][k] - b["times"][k])
            d2 = abs(b["times"][k] - c["times"][k])
            ps.append(f"{math.log2(d1 / d2):.2f}" if d1 > 0 and d2 > 0 else "-")
        except IndexError:
            ps.append("-")
    return ps


def table(res, ref, modes):
    lines = ["| mode | N | wall [s] | events | t_1 - ref [s] | t_2 - ref [s] | t_3 - ref [s] |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(res, key=lambda r: (r["mode"], r["n"])):
        err = [f"{r['times'][k] - ref[k]:+.2e}" if k < len(r["times"]) else "-" for k in range(3)]
        lines.append(f"| {r['mode']} | {r['n']} | {r['wall']:.0f} | {len(r['times'])} | "
                     + " | ".join(err) + " |")
    lines += ["", "Observed orders log2(|t_N - t_2N| / |t_2N - t_4N|) by the middle N:", "",
              "| mode | N | event 1 | event 2 | event 3 |", "|---|---|---|---|---|"]
    for m in modes:
        ladder = sorted((r for r in res if r["mode"] == m), key=lambda r: r["n"])
        for a, b, c in zip(ladder, ladder[1:], ladder[2:]):
            lines.append(f"| {m} | {b['n']} | " + " | ".join(orders(a, b, c)) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_seeded")
    ap.add_argument("--n", default="128,256,512")
    ap.add_argument("--modes", default="0,1,3,4,5")
    ap.add_argument("--fine-n", default="1024")
    ap.add_argument("--fine-modes", default="0,5")
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    print(f"mode 0 against layer_rhs: max relative difference {check_mode0(args.scene):.2e}")
    modes = [int(x) for x in args.modes.split(",")]
    jobs = [(args.scene, int(n), m, args.rtol) for n in args.n.split(",") for m in modes]
    if args.fine_n:
        jobs += [(args.scene, int(n), int(m), args.rtol) for n in args.fine_n.split(",")
                 for m in args.fine_modes.split(",")]
    with ProcessPoolExecutor(args.workers) as ex:
        ref = ex.submit(reference, args.scene, args.rtol)
        res = list(ex.map(solve, sorted(jobs, key=lambda j: -j[1])))
        ref = ref.result()
    text = (f"{args.scene}, rtol {args.rtol:g}. Reference (the package on a refined grid of 2048 "
            "cells): event times " + ", ".join(f"{x:.7e}" for x in ref) + " s.\n\n"
            + table(res, ref, sorted({j[2] for j in jobs})))
    print(text)
    if args.out:
        Path(args.out).write_text("# Shear-band discretisations after the first event\n\nGenerated by "
                                  f"`python benchmarks/band_schemes.py --out {args.out}` on stzfield "
                                  f"{stzfield.__version__}.\n\n{NOTE}\n\n{text}\n")


if __name__ == "__main__":
    main()
