"""Experiment: does a moving mesh make a shear band converge faster after its first event?

    python benchmarks/band_moving_mesh.py [--scenes shear_band_seeded,shear_band_h1mm]
        [--n 64,128,256] [--tau 1e-4] [--beta 4] [--cap 32] [--faces upwind,muscl]
        [--rtol 1e-8] [--workers 2] [--cache FILE.jsonl] [--out FILE.md]

After the first slip event a band erodes a jammed core (docs/shear_bands.md, *Why first
order*); on a fixed grid the front crosses one cell at a time and the later events converge
at first order. Here the grid moves (r-adaptivity, as in Huang & Russell, *Adaptive Moving
Mesh Methods*, 2011): N cells between nodes 0 = x_0 < x_1 < … < x_N = h, the interior nodes
moved by the moving-mesh PDE MMPDE5 with a local normalisation,

    ẋ_j = N²/(π² τ) (M_j Δ_j − M_{j−1} Δ_{j−1}) / ((M_j + M_{j−1})/2),

whose equilibrium equidistributes M Δ (mesh mode k relaxes at k²/τ). The monitor of cell j
is M_j = min(1 + h |∂zχ|_j / β, cap), smoothed once by (1, 2, 1)/4: β sets how strongly the
cells gather where χ is steep (with a total variation V of χ across the layer, a fraction
of about V/(V + β) of them), and the cap keeps them at most about cap times narrower than
the layer's mean (without it the cells at a jammed front shrink without bound: 0.015 µm at
N = 128 on shear_band_seeded, and N = 256 stops with a step below round-off). The χ
equation is its finite-volume form on the moving cells (Reynolds transport):

    χ̇_i = S_i + [F_{i+1} − F_i + ẋ_{i+1}(χ̂_{i+1} − χ_i) − ẋ_i(χ̂_i − χ_i)] / Δ_i,

with F_j = D_j (χ_j − χ_{j−1}) / (c_j − c_{j−1}) at node j (c the cell centres, D_j the
package's face rule D0 + ℓ²(|γ̇pl_{j−1}| + |γ̇pl_j|)/2) and χ̂_j the value of χ that the moving
face sweeps: the upwind cell's (``upwind``: monotone, first order), the upwind cell's
linear reconstruction with the minmod of its two one-sided slopes, evaluated at the node
(``muscl``: TVD, second order where χ is smooth; the stencil stays within the same
band), or the linear interpolation between the two centres (``central``; on
shear_band_seeded at N = 64 it had not finished after 15 minutes). μ̇ = (G/p)(v/h −
Σ Δ_i γ̇pl_i / h) and ṡ = Σ Δ_i γ̇pl_i as in the package. With the mesh at rest (τ = 0) on
a uniform grid this is the package's right side (checked at start, to round-off). The
state is interleaved (χ_0, x_1, χ_1, …, x_{N−1}, χ_{N−1}, μ, s) so that the Jacobian is
banded (half-bandwidth 7) except for the μ column and the μ and s rows; it is built by
coloured finite differences, the dense rows from each cell's share Δ_i γ̇pl_i.

Integrated by scipy's Radau at rtol 1e-8 from a uniform grid; event times (stress peaks)
and stress drops μ_peak − μ_min (both from event functions on dμ/dt) against the package's
run on the refined grid of ``band_convergence.py`` with many cells (SCENES; the run on half
as many shows the reference's own error), beside the package on uniform grids of the same
N and 2N, 4N. A second table gives each event's largest slip rate (between its μ peak and
trough) and the band width at that instant (``slip_peaks``; the package's from its stored
samples, as band_convergence.py reads them).
With ``--cache`` each result is kept as a JSON line and not computed again. Without
``--n`` the runs of ``EXTRA`` are added to the ladders. For scenes without vibration or
friction noise.
"""

import argparse
import json
import math
import multiprocessing
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

import stzfield
from stzfield.diagnostics import localization, stress_events
from stzfield.layer import C_D0, C_ELL2, C_FLAGS, C_GP, C_H, C_V, layer_rhs
from stzfield.profiles import initial_chi
from stzfield.runner import build_model, initial_vector
from stzfield.terms import local_rate

sys.path.insert(0, str(Path(__file__).parent))
from band_convergence import band_scene, event_peaks  # noqa: E402
from band_schemes import orders  # noqa: E402

UPWIND, CENTRAL, MUSCL = 0, 1, 2
FACES = {"upwind": UPWIND, "central": CENTRAL, "muscl": MUSCL}
HALF_BAND = 8  # rows depend on columns within 7 of theirs in the interleaved order


@nb.njit
def _minmod_slope(chi, cen, i, n):
    """The minmod of the one-sided slopes of χ at cell i (0 at the walls' cells)."""
    if i == 0 or i == n - 1:
        return 0.0
    a = (chi[i] - chi[i - 1]) / (cen[i] - cen[i - 1])
    b = (chi[i + 1] - chi[i]) / (cen[i + 1] - cen[i])
    if a * b <= 0.0:
        return 0.0
    return a if abs(a) < abs(b) else b


@nb.njit
def rhs(y, P, C, n, tau, beta, cap, face, f, share):
    """The moving-mesh right side (module docstring); share[i] = Δ_i γ̇pl_i."""
    h = C[C_H]
    effects = int(C[C_FLAGS])
    mu = y[2 * n - 1]
    X = np.empty(n + 1)
    X[0], X[n] = 0.0, h
    for j in range(1, n):
        X[j] = y[2 * j - 1]
    chi = np.empty(n)
    for i in range(n):
        chi[i] = y[2 * i]
    dz = X[1:] - X[:-1]
    cen = 0.5 * (X[1:] + X[:-1])
    S = np.empty(n)
    g = np.empty(n)
    for i in range(n):
        out = local_rate(mu, chi[i], 0.0, 0.0, P, effects)
        S[i], g[i] = out[0], out[3]
    # monitor
    grad = np.empty(n)
    for i in range(n):
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        grad[i] = abs(chi[b] - chi[a]) / (cen[b] - cen[a])
    M0 = np.minimum(1.0 + h * grad / beta, cap)
    M = np.empty(n)
    for i in range(n):
        a, b = max(i - 1, 0), min(i + 1, n - 1)
        M[i] = 0.25 * (M0[a] + 2.0 * M0[i] + M0[b])
    # mesh velocity at the nodes (0 at the walls)
    xd = np.zeros(n + 1)
    if tau > 0.0:
        k = n * n / (math.pi ** 2 * tau)
        for j in range(1, n):
            xd[j] = k * (M[j] * dz[j] - M[j - 1] * dz[j - 1]) / (0.5 * (M[j] + M[j - 1]))
    # fluxes and swept values at the nodes
    F = np.zeros(n + 1)
    hat = np.zeros(n + 1)
    D0, ell2 = C[C_D0], C[C_ELL2]
    for j in range(1, n):
        if effects & 4:
            F[j] = (D0 + 0.5 * ell2 * (abs(g[j - 1]) + abs(g[j]))) * (chi[j] - chi[j - 1]) \
                / (cen[j] - cen[j - 1])
        if face == UPWIND:
            hat[j] = chi[j] if xd[j] > 0.0 else chi[j - 1]
        elif face == MUSCL:
            up = j if xd[j] > 0.0 else j - 1
            hat[j] = chi[up] + (X[j] - cen[up]) * _minmod_slope(chi, cen, up, n)
        else:
            w = (X[j] - cen[j - 1]) / (cen[j] - cen[j - 1])
            hat[j] = chi[j - 1] + w * (chi[j] - chi[j - 1])
    total = 0.0
    for i in range(n):
        f[2 * i] = S[i] + (F[i + 1] - F[i] + xd[i + 1] * (hat[i + 1] - chi[i])
                           - xd[i] * (hat[i] - chi[i])) / dz[i]
        share[i] = dz[i] * g[i]
        total += share[i]
    for j in range(1, n):
        f[2 * j - 1] = xd[j]
    f[2 * n - 1] = C[C_GP] * (C[C_V] / h - total / h)
    f[2 * n] = total


class Problem:
    def __init__(self, scene, tau, beta, cap, face):
        model = build_model(scene)
        self.P, self.C = model.args[0].copy(), model.args[1].copy()
        self.model = model
        n = self.n = model.n
        y0 = initial_vector(scene, model)
        h = self.C[C_H]
        self.y0 = np.empty(2 * n + 1)
        self.y0[0:2 * n:2] = y0[:n]
        self.y0[1:2 * n - 1:2] = np.arange(1, n) * h / n
        self.y0[2 * n - 1:] = y0[n:n + 2]
        self.tau, self.beta, self.cap, self.face = tau, beta, cap, face
        self.f, self.share = np.empty(2 * n + 1), np.empty(n)
        self.nfev = 0
        self.xmin = h / n  # smallest cell met at an accepted output time

    def __call__(self, t, y):
        self.nfev += 1
        rhs(y, self.P, self.C, self.n, self.tau, self.beta, self.cap, self.face, self.f,
            self.share)
        return self.f.copy()

    def with_shares(self, y):
        rhs(y, self.P, self.C, self.n, self.tau, self.beta, self.cap, self.face, self.f,
            self.share)
        return self.f.copy(), self.share.copy()

    def jac(self, t, y):
        """Coloured finite differences: columns of the band part in 2·HALF_BAND + 1 groups,
        each row taking the one perturbed column of a group within HALF_BAND; the μ and s
        rows from the cells' shares (each share depends on columns within ±1); the μ
        column by one difference."""
        n, m = self.n, 2 * self.n + 1
        nb_ = 2 * n - 1
        f0, s0 = self.with_shares(y)
        rows, cols, vals = [], [], []
        K = 2 * HALF_BAND + 1
        mu_row = np.zeros(nb_)
        for c in range(K):
            idx = np.arange(c, nb_, K)
            dy = np.where(idx % 2 == 0, 1e-7 * np.maximum(np.abs(y[idx]), 1e-3),
                          1e-7 * self.C[C_H] / n)
            yp = y.copy()
            yp[idx] += dy
            f1, s1 = self.with_shares(yp)
            owner = np.full(nb_, -1)
            step = np.zeros(nb_)
            for k, j in enumerate(idx):
                lo, hi = max(0, j - HALF_BAND), min(nb_, j + HALF_BAND + 1)
                owner[lo:hi] = j
                step[lo:hi] = dy[k]
            i = np.flatnonzero(owner >= 0)
            d = (f1[i] - f0[i]) / step[i]
            keep = d != 0.0
            rows.append(i[keep]), cols.append(owner[i][keep]), vals.append(d[keep])
            ds = s1 - s0  # shares of cells 0..n-1; cell i sits at column 2i
            for k, j in enumerate(idx):
                cells = (j // 2,) if j % 2 == 0 else ((j - 1) // 2, (j + 1) // 2)
                mu_row[j] = sum(ds[q] for q in cells) / dy[k]
        self.nfev += K + 1
        yp = y.copy()
        dmu = 1e-7 * max(abs(y[nb_]), 1e-3)
        yp[nb_] += dmu
        f1 = self(t, yp)
        col = (f1 - f0) / dmu
        rows.append(np.arange(m)), cols.append(np.full(m, nb_)), vals.append(col)
        Gp, h = self.C[C_GP], self.C[C_H]
        rows.append(np.full(nb_, nb_)), cols.append(np.arange(nb_)), vals.append(-Gp / h * mu_row)
        rows.append(np.full(nb_, nb_ + 1)), cols.append(np.arange(nb_)), vals.append(mu_row)
        return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(m, m))


def check_fixed(scene_name="shear_band_seeded", n=64):
    """With the mesh at rest (τ = 0 switches the motion off) on the uniform grid the right
    side is the package's layer_rhs (relative difference)."""
    prob = Problem(scene_of(scene_name, "uniform", n, 1e-8, None), 0.0, 4.0, 32.0, UPWIND)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(5):
        y = prob.y0.copy()
        y[0:2 * n:2] *= 1.0 + 0.5 * rng.random(n)
        y[2 * n - 1] = 0.3 + 0.3 * rng.random()
        f, gpl = np.empty(n + 2), np.empty(n)
        yl = np.concatenate([y[0:2 * n:2], y[2 * n - 1:]])
        layer_rhs(0.0, yl, *[a.copy() for a in prob.model.args], f, gpl)
        mine = prob(0.0, y)
        mine = np.concatenate([mine[0:2 * n:2], mine[2 * n - 1:]])
        worst = max(worst, float(np.max(np.abs(mine - f) / (np.abs(f) + 1e-12 * np.abs(f).max()))))
    return worst


def _moved_state(scene_name, n, face, seed):
    """A moving-mesh problem and a test state: the nodes moved off the uniform grid by up
    to ±15 % of a cell, χ scaled by 1 … 1.8 at random, μ = 0.36."""
    prob = Problem(scene_of(scene_name, "uniform", n, 1e-8, None), 1e-4, 4.0, 32.0, face)
    rng = np.random.default_rng(seed)
    y = prob.y0.copy()
    y[0:2 * n:2] *= 1.0 + 0.8 * rng.random(n)
    y[1:2 * n - 1:2] += (rng.random(n - 1) - 0.5) * 0.3 * prob.C[C_H] / n
    y[2 * n - 1] = 0.36
    return prob, y


def check_jacobian(scene_name="shear_band_seeded", n=32):
    """The coloured Jacobian against one-column-at-a-time differences with the same steps,
    on a moved mesh with random χ, for every face rule (max difference / max entry): any
    dependence outside HALF_BAND would show."""
    worst = 0.0
    for face in FACES.values():
        prob, y = _moved_state(scene_name, n, face, seed=2)
        h = prob.C[C_H]
        J = prob.jac(0.0, y).toarray()
        f0, D = prob(0.0, y), np.zeros_like(J)
        for k in range(y.size):
            d = 1e-7 * h / n if k % 2 and k < 2 * n - 1 else 1e-7 * max(abs(y[k]), 1e-3)
            yp = y.copy()
            yp[k] += d
            D[:, k] = (prob(0.0, yp) - f0) / d
        worst = max(worst, float(np.abs(J - D).max() / np.abs(D).max()))
    return worst


def check_conservation(scene_name="shear_band_seeded", n=32):
    """d/dt Σ χ_i Δ_i = Σ Δ_i χ̇_i + χ_i Δ̇_i against Σ Δ_i S_i (the fluxes and swept terms
    telescope, the walls hold still) on a moved mesh with random χ, for every face rule:
    the largest difference relative to Σ |Δ_i χ̇_i| + |χ_i Δ̇_i|."""
    worst = 0.0
    for face in FACES.values():
        prob, y = _moved_state(scene_name, n, face, seed=3)
        h = prob.C[C_H]
        f = prob(0.0, y)
        X = np.concatenate([[0.0], y[1:2 * n - 1:2], [h]])
        xd = np.concatenate([[0.0], f[1:2 * n - 1:2], [0.0]])
        dz, chi = np.diff(X), y[0:2 * n:2]
        S = np.array([local_rate(y[2 * n - 1], c, 0.0, 0.0, prob.P, int(prob.C[C_FLAGS]))[0]
                      for c in chi])
        terms = np.concatenate([dz * f[0:2 * n:2], chi * np.diff(xd)])
        worst = max(worst, abs(terms.sum() - (dz * S).sum()) / np.abs(terms).sum())
    return worst


def scene_of(scene_name, spacing, n, rtol, duration):
    scene = band_scene(scene_name, spacing, n, rtol)
    return scene.derive([f"loading.duration={duration}"]) if duration else scene


def package_events(scene):
    """The package's run of ``scene`` (no file kept): its first three events' times, peak
    and minimum μ, and the wall time of the whole run call [s]."""
    import tempfile

    from stzfield.diagnostics import slip_events

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        d = stzfield.read_output(stzfield.run(scene, Path(tmp) / "run.h5", progress=False))
        wall = time.perf_counter() - t0
    ev = slip_events(d)
    peaks = event_peaks(d, ev)
    cells = np.diff(d["z_edges"], axis=1) if "z_edges" in d else d["dz"]
    return {"times": ev["peak_times"][:3].tolist(), "mu_peaks": ev["peak_mu"][:3].tolist(),
            "mu_mins": ev["min_mu"][:3].tolist(),
            "v_peaks": [r["peak_slip_rate"] for r in peaks],
            "widths": [r["band_width"] for r in peaks], "min_cell": float(cells.min()),
            "steps": int(d["attrs"]["solver_steps"]),
            "rejected": int(d["attrs"]["solver_rejected"])}, wall


def reference(scene_name, n, rtol, duration):
    """Events of the package's run on the refined grid of band_convergence."""
    return package_events(scene_of(scene_name, "refined", n, rtol, duration))[0]


def solve(job):
    scene_name, n, tau, beta, cap, face, rtol, duration = job
    scene = scene_of(scene_name, "uniform", n, rtol, duration)
    prob = Problem(scene, tau, beta, cap, FACES[face])
    T = scene["loading.duration"]
    imu = 2 * n - 1

    def extremum(direction):  # dμ/dt = 0, falling through zero at a peak
        def dmu(t, y):
            return prob(t, y)[imu]
        dmu.direction = direction
        return dmu
    t_eval = np.linspace(0.0, T, 4001)
    t0 = time.perf_counter()
    sol = solve_ivp(prob, (0.0, T), prob.y0, method="Radau", jac=prob.jac, rtol=rtol,
                    atol=rtol * 1e-3, t_eval=t_eval, dense_output=True,
                    events=(extremum(-1.0), extremum(1.0)))
    wall = time.perf_counter() - t0
    if sol.status != 0:
        return {"n": n, "tau": tau, "beta": beta, "cap": cap, "face": face, "wall": wall,
                "failed": sol.message, "times": []}
    te = np.concatenate(sol.t_events)
    mue = np.concatenate([ye[:, imu] for ye in sol.y_events if len(ye)] or [[]])
    t = np.concatenate([sol.t, te])
    mu = np.concatenate([sol.y[imu], mue])
    order = np.argsort(t, kind="stable")
    t, mu = t[order], mu[order]
    peaks, mins = stress_events(t, mu)
    X = sol.y[1:2 * n - 1:2]
    h = prob.C[C_H]
    cells = np.diff(np.vstack([np.zeros(X.shape[1]), X, np.full(X.shape[1], h)]), axis=0)
    chi = sol.y[0:2 * n:2]
    v_peaks, widths = slip_peaks(prob, sol, t[peaks][:3], t[mins][:3])
    return {"n": n, "tau": tau, "beta": beta, "cap": cap, "face": face, "wall": wall,
            "nfev": prob.nfev,
            "times": t[peaks].tolist(), "mu_peaks": mu[peaks][:3].tolist(),
            "mu_mins": mu[mins][:3].tolist(), "min_cell": float(cells.min()),
            "min_chi": float(chi.min()), "v_peaks": v_peaks, "widths": widths}


def solve_compiled(job):
    """The same run by the package's compiled moving mesh (``stzfield.moving``: RODAS4 with
    banded solves; MUSCL only). Slip-rate peaks from the accepted steps: ṡ at each step's
    end, the profile kept at every local maximum of ṡ above 5 % of the largest so far (the
    steps there are 1e-8 s or shorter)."""
    from stzfield import moving

    scene_name, n, tau, beta, cap, face, rtol, duration, _ = job
    base = {"n": n, "tau": tau, "beta": beta, "cap": cap, "face": face, "engine": "compiled"}
    if face != "muscl":
        return dict(base, wall=0.0, failed="the compiled mesh has MUSCL swept values only",
                    times=[])
    scene = scene_of(scene_name, "uniform", n, rtol, duration)
    ts, mus, snaps, last = [], [], [], []
    state = {"vmax": 0.0, "min_chi": math.inf}

    def on_step(integ):
        lay = integ.model.layout
        v = integ.out[moving.OUT_SDOT]
        if not math.isfinite(v):
            v = integ.model.rhs(integ.y, t=integ.t)[-1]
        v = float(v)
        ts.append(integ.t)
        mus.append(float(lay.mu(integ.y)))
        state["min_chi"] = min(state["min_chi"], float(lay.chi(integ.y).min()))
        last.append((integ.t, v, integ.y.copy()))  # the step updates y in place
        del last[:-3]
        if len(last) == 3 and last[0][1] < last[1][1] >= last[2][1] \
                and last[1][1] >= 0.05 * state["vmax"]:
            snaps.append(last[1])
        state["vmax"] = max(state["vmax"], v)

    try:
        r = moving.simulate(scene, tau, beta, cap, on_step=on_step)
    except stzfield.SolverError as e:
        return dict(base, wall=0.0, failed=str(e), times=[])
    t = np.concatenate([ts, r["extrema_t"]])
    mu = np.concatenate([mus, r["extrema_mu"]])
    order = np.argsort(t, kind="stable")
    t, mu = t[order], mu[order]
    peaks, mins = stress_events(t, mu)
    model, h = r["model"], scene["loading.h"]
    v_peaks, widths = [], []
    for a, b in zip(t[peaks][:3], t[mins][:3]):
        inside = [sn for sn in snaps if a <= sn[0] <= b]
        if not inside:
            break
        ts_, v, y = max(inside, key=lambda sn: sn[1])
        v_peaks.append(v)
        widths.append(float(localization(model.plastic_rate(y), h, model.layout.dz(y))[1]))
    return dict(base, wall=r["wall"], nfev=r["stats"]["nfev"], steps=r["stats"]["steps"],
                rejected=r["stats"]["rejected"], times=t[peaks].tolist(),
                mu_peaks=mu[peaks][:3].tolist(), mu_mins=mu[mins][:3].tolist(),
                min_cell=r["smallest_cell"], min_chi=state["min_chi"], v_peaks=v_peaks,
                widths=widths)


def solve_run(job):
    """The same run as ``solve_compiled`` through ``stzfield.run`` with grid.spacing =
    'moving': the wall includes sampling and writing the file; events, peak slip rates and
    band widths are read from the stored samples (``package_events``; the smallest cell
    over the stored samples, not every step)."""
    scene_name, n, tau, beta, cap, face, rtol, duration, _ = job
    base = {"n": n, "tau": tau, "beta": beta, "cap": cap, "face": face, "engine": "run"}
    if face != "muscl":
        return dict(base, wall=0.0, failed="the compiled mesh has MUSCL swept values only",
                    times=[])
    scene = scene_of(scene_name, "moving", n, rtol, duration).derive(
        [f"grid.mesh_tau={tau!r}", f"grid.mesh_beta={beta!r}", f"grid.mesh_cap={cap!r}"])
    try:
        events, wall = package_events(scene)
    except stzfield.SolverError as e:
        return dict(base, wall=0.0, failed=str(e), times=[])
    return dict(base, wall=wall, **events)


def slip_peaks(prob, sol, t_peaks, t_mins):
    """The largest slip rate v = ṡ between each μ peak and the following trough, from the
    dense output (400 samples, then a bounded scalar search between the neighbours of the
    largest to 1e-15 s), and the band width (FWHM of γ̇pl(z) on the moved cells,
    ``diagnostics.localization``) at that instant."""
    n, h = prob.n, prob.C[C_H]

    def rate(t):
        return prob(t, sol.sol(t))[2 * n]

    v_peaks, widths = [], []
    for a, b in zip(t_peaks, t_mins):
        ts = np.linspace(a, b, 400)
        k = int(np.argmax([rate(x) for x in ts]))
        lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, ts.size - 1)]
        best = minimize_scalar(lambda x: -rate(x), bounds=(lo, hi), method="bounded",
                               options={"xatol": 1e-15})
        t_star = best.x if -best.fun >= rate(ts[k]) else ts[k]
        y = sol.sol(t_star)
        X = np.concatenate([[0.0], y[1:2 * n - 1:2], [h]])
        gpl = [local_rate(y[2 * n - 1], c, 0.0, 0.0, prob.P, int(prob.C[C_FLAGS]))[3]
               for c in y[0:2 * n:2]]
        v_peaks.append(float(rate(t_star)))
        widths.append(float(localization(np.array(gpl), h, np.diff(X))[1]))
    return v_peaks, widths


SCENES = {  # N ladder, cells of the refined reference, duration [s] (three events), faces
    "shear_band_seeded": ((64, 128, 256, 512), 4096, None, "upwind,muscl"),
    "shear_band_h1mm": ((32, 64, 128, 256), 4096, 0.012, "upwind,muscl"),
    "shear_band_thin": ((64, 128, 256), 2048, None, "muscl"),
}
EXTRA = {  # runs beside the ladders (N, β, cap, face, rtol or None): a cap growing with N,
    # no cap, muscl at β = 2; h1mm's N = 512, and N = 256 at a tighter tolerance (its
    # time-integration error)
    "shear_band_seeded": ((64, 4.0, 16.0, "upwind", None), (256, 4.0, 64.0, "upwind", None),
                          (128, 4.0, math.inf, "upwind", None),
                          (256, 4.0, math.inf, "upwind", None),
                          *((n, 2.0, 32.0, "muscl", None) for n in (64, 128, 256))),
    "shear_band_h1mm": ((512, 4.0, 32.0, "muscl", None), (256, 4.0, 32.0, "muscl", 1e-9)),
    # β = 0.05, so that the seed (h|∂zχ| ≈ 0.11) draws cells (N = 256 had not finished
    # after 40 min)
    "shear_band_thin": ((64, 0.05, 32.0, "muscl", None), (128, 0.05, 32.0, "muscl", None)),
}


def package_uniform(job):
    """The package (rodas4) on the uniform grid of N cells: events and wall."""
    scene_name, n, rtol, duration = job
    events, wall = package_events(scene_of(scene_name, "uniform", n, rtol, duration))
    return {"n": n, "wall": wall, **events}


def _drops(r):
    """Stress drops μ_peak − μ_min of the first three events ([] if not recorded)."""
    return [p - m for p, m in zip(r.get("mu_peaks", []), r.get("mu_mins", []))]


def _errors(r, ref):
    dt = [f"{r['times'][k] - ref['times'][k]:+.2e}" if k < len(r["times"]) else "-"
          for k in range(3)]
    mine, theirs = _drops(r), _drops(ref)
    dd = [f"{mine[k] - theirs[k]:+.1e}" if k < min(len(mine), len(theirs)) else "-"
          for k in (1, 2)]
    return dt + dd


def _matches(r, ref):
    """The run's first three events are the reference's (each within half the time since
    the event before): coarse grids make other events."""
    gaps = np.diff([0.0, *ref["times"]])
    return len(r["times"]) >= 3 and all(abs(r["times"][k] - ref["times"][k]) < 0.5 * gaps[k]
                                        for k in range(3))


def table(runs, uniform, ref, rtol):
    """Markdown tables of the (job, result) pairs ``runs`` beside the uniform runs."""
    res = [dict(r, label=f"moving, {r['face']}" + (f", rtol {j[6]:g}" if j[6] != rtol else "")
                + (f", {j[8]}" if len(j) > 8 else "")) for j, r in runs]
    lines = ["| grid | τ [s] | β | cap | N | wall [s] | smallest cell [µm] | events | "
             "t_1 - ref [s] | t_2 - ref [s] | t_3 - ref [s] | Δμ_2 - ref | Δμ_3 - ref |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(uniform, key=lambda r: r["n"]):
        lines.append(f"| uniform (package) | | | | {r['n']} | {r['wall']:.1f} | "
                     f"{1e6 * r['h'] / r['n']:.2f} | {len(r['times'])} | "
                     + " | ".join(_errors(r, ref)) + " |")
    key = lambda r: (r["label"], r["tau"], r["beta"], r["cap"], r["n"])  # noqa: E731
    for r in sorted(res, key=key):
        head = f"| {r['label']} | {r['tau']:g} | {r['beta']:g} | {r['cap']:g} | {r['n']} "
        if "failed" in r:
            lines.append(head + f"| {r['wall']:.0f} | - | failed: {r['failed']} | | | | | |")
        else:
            lines.append(head + f"| {r['wall']:.{1 if r.get('engine') else 0}f} | "
                         f"{1e6 * r['min_cell']:.2f} | "
                         f"{len(r['times'])} | " + " | ".join(_errors(r, ref)) + " |")
    lines += ["", "Observed orders log2(|q_N - q_2N| / |q_2N - q_4N|) by the middle N, of the "
              "event times t_k and the stress drops Δμ_k, for triples whose runs all have the "
              "reference's three events:", "",
              "| grid | τ [s] | β | cap | N | t_1 | t_2 | t_3 | Δμ_2 | Δμ_3 |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    groups = {("uniform (package)", "", "", ""): sorted(uniform, key=lambda r: r["n"])}
    for r in sorted(res, key=key):
        if "failed" not in r:
            groups.setdefault((r["label"], f"{r['tau']:g}", f"{r['beta']:g}",
                               f"{r['cap']:g}"), []).append(r)
    for g, (a, b, c) in _triples(groups, ref):
        drops = orders(*({"times": _drops(r)[1:]} for r in (a, b, c)), events=2)
        lines.append(f"| {' | '.join(g)} | {b['n']} | "
                     + " | ".join(orders(a, b, c) + drops) + " |")
    return "\n".join(lines)


def _triples(groups, ref):
    """(group, (runs N, 2N, 4N)) of each ladder (runs sorted by N) whose three runs all
    have the reference's three events."""
    for g, ladder in groups.items():
        for a, b, c in zip(ladder, ladder[1:], ladder[2:]):
            if b["n"] == 2 * a["n"] and c["n"] == 2 * b["n"] \
                    and all(_matches(r, ref) for r in (a, b, c)):
                yield g, (a, b, c)


def _rel(r, ref, key):
    return [f"{r[key][k] / ref[key][k] - 1:+.1e}" if k < min(len(r[key]), len(ref[key]))
            else "-" for k in range(3)]


def peak_table(runs, uniform, ref, check, rtol):
    """The largest slip rate of each event and the band width at that instant, relative to
    the reference's, and their observed orders; runs cached before these were measured
    are left out."""
    res = [dict(r, label=f"moving, {r['face']}" + (f", rtol {j[6]:g}" if j[6] != rtol else "")
                + (f", {j[8]}" if len(j) > 8 else "") + f", τ {r['tau']:g}, β {r['beta']:g}, "
                f"cap {r['cap']:g}")
           for j, r in runs if "v_peaks" in r]
    rows = [dict(r, label="uniform (package)") for r in sorted(uniform, key=lambda r: r["n"])]
    rows += sorted(res, key=lambda r: (r["label"], r["n"]))
    lines = ["Largest slip rate v_k of event k (between its μ peak and trough) and the band "
             "width w_k (FWHM of γ̇pl(z)) at that instant, relative to the reference's: "
             + ", ".join(f"{x:.5g}" for x in ref["v_peaks"]) + " m/s; "
             + ", ".join(f"{1e6 * x:.4g}" for x in ref["widths"]) + " µm. The reference on "
             "half as many cells differs by " + " | ".join(_rel(check, ref, "v_peaks")) + " (v) "
             "and " + " | ".join(_rel(check, ref, "widths")) + " (w).", "",
             "| grid | N | v_1 | v_2 | v_3 | w_1 | w_2 | w_3 |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "failed" not in r:
            lines.append(f"| {r['label']} | {r['n']} | "
                         + " | ".join(_rel(r, ref, "v_peaks") + _rel(r, ref, "widths")) + " |")
    lines += ["", "Observed orders of v_k and w_k (triples N, 2N, 4N whose runs all have the "
              "reference's three events):", "",
              "| grid | N | v_1 | v_2 | v_3 | w_1 | w_2 | w_3 |", "|---|---|---|---|---|---|---|---|"]
    groups = {}
    for r in rows:
        if "failed" not in r:
            groups.setdefault(r["label"], []).append(r)
    for label, triple in _triples(groups, ref):
        ps = [p for key in ("v_peaks", "widths")
              for p in orders(*({"times": x[key]} for x in triple))]
        lines.append(f"| {label} | {triple[1]['n']} | " + " | ".join(ps) + " |")
    return "\n".join(lines)


class Cache:
    """Results kept as JSON lines, one per run, so that a table can grow run by run."""

    def __init__(self, path):
        self.path = Path(path) if path else None
        self.rows = {}
        if self.path and self.path.exists():
            data = self.path.read_bytes()
            lines = data.split(b"\n")  # the last item: what follows the last newline
            torn = False
            for k, line in enumerate(lines, 1):
                last = k == len(lines)
                if last and not line.strip():
                    break
                try:
                    row = json.loads(line)
                    self.rows[json.dumps(row["job"])] = row["result"]
                except (ValueError, KeyError, TypeError):
                    if last and k > 1 and line.startswith(b'{"job": '):
                        # a write cut by a kill: every line before it is a result line
                        print(f"--cache {self.path}: its last line is cut off (a killed "
                              "run); dropped, that run is done again", file=sys.stderr)
                        with self.path.open("r+b") as f:
                            f.truncate(len(data) - len(line))
                        torn = True
                        break
                    _refuse(f"--cache {self.path}: line {k} is not a result line (a damaged or "
                            "foreign file); delete that line or give another file")
            if not torn and lines[-1].strip():  # a whole last row without its newline
                with self.path.open("ab") as f:
                    f.write(b"\n")

    def get(self, job):
        return self.rows.get(json.dumps(list(job)))

    def put(self, job, result):
        self.rows[json.dumps(list(job))] = result
        if self.path:
            with self.path.open("a") as f:
                f.write(json.dumps({"job": list(job), "result": result}) + "\n")


def scene_jobs(scene_name, args):
    """The moving-mesh jobs of a scene, its reference, the reference's check on half as
    many cells and the package's uniform runs."""
    ladder, ref_n, duration, faces = SCENES[scene_name]
    ns = [int(x) for x in args.n.split(",")] if args.n else ladder
    tail = (args.engine,) if args.engine != "scipy" else ()
    jobs = [(scene_name, n, float(tau), float(beta), float(cap), face, args.rtol, duration, *tail)
            for n in ns for tau in args.tau.split(",") for beta in args.beta.split(",")
            for cap in args.cap.split(",")
            for face in (args.faces or ("muscl" if tail else faces)).split(",")]
    if not args.n and args.engine == "scipy":
        jobs += [(scene_name, n, 1e-4, beta, cap, face, rtol or args.rtol, duration)
                 for n, beta, cap, face, rtol in EXTRA[scene_name]]
    ref_rtol = args.ref_rtol or args.rtol
    ref_job = ("reference", scene_name, ref_n, ref_rtol, duration)
    uni_jobs = [("uniform", scene_name, n, args.rtol, duration)
                for n in sorted({j[1] * k for j in jobs for k in (1, 2, 4)})]
    return jobs, ref_job, ("reference", scene_name, ref_n // 2, ref_rtol, duration), uni_jobs


def check_grids(scene_name, args):
    """Every grid of the scene's jobs takes its initial χ (a seed between cell centres is
    refused), before any run."""
    jobs, _, _, uni_jobs = scene_jobs(scene_name, args)
    for n in sorted({j[1] for j in jobs} | {j[2] for j in uni_jobs}):
        try:
            initial_chi(scene_of(scene_name, "uniform", n, args.rtol, None))
        except stzfield.SceneError as e:
            _refuse(f"{scene_name} on {n} cells: {e}")


def run_scene(scene_name, args, cache, ex):
    jobs, ref_job, check_job, uni_jobs = scene_jobs(scene_name, args)
    ref_n, duration = ref_job[2], ref_job[4]
    # runs kept from before the slip-rate peaks were measured: the package's (seconds) are
    # run again, the moving mesh's only where --n names them
    todo = [j for j in jobs if cache.get(j) is None
            or (args.n and "v_peaks" not in cache.get(j) and "failed" not in cache.get(j))]
    futures = {}
    for j in (ref_job, check_job):
        if cache.get(j) is None or "v_peaks" not in cache.get(j):
            futures[j] = ex.submit(reference, *j[1:])
    for j in uni_jobs:
        if cache.get(j) is None or "v_peaks" not in cache.get(j):
            futures[j] = ex.submit(package_uniform, j[1:])
    for j in sorted(todo, key=lambda j: -j[1]):
        futures[j] = ex.submit({"compiled": solve_compiled, "run": solve_run}.get(
            j[8] if len(j) > 8 else "", solve), j)
    jobs_of = {fut: j for j, fut in futures.items()}
    for fut in as_completed(jobs_of):  # each kept as it ends: an interrupt loses only the rest
        j = jobs_of[fut]
        cache.put(j, fut.result())
        print(j, cache.get(j), flush=True)
    ref = cache.get(ref_job)
    h = stzfield.load_scene(scene_name)["loading.h"]
    uniform = [dict(cache.get(j), h=h) for j in uni_jobs]
    check = cache.get(check_job)
    return (f"### {scene_name}\n\nrtol {args.rtol:g}"
            + (f" (the reference's {args.ref_rtol:g})" if args.ref_rtol else "") + ", "
            + (f"the first {duration * 1e3:g} ms. " if duration else "the whole run. ")
            + f"Reference: the package on {ref_n} cells of the refined grid (the window of "
            "benchmarks/band_convergence.py), event times "
            + ", ".join(f"{x:.7e}" for x in ref["times"]) + " s, stress drops "
            + ", ".join(f"{x:.5f}" for x in _drops(ref)) + f". The same on {ref_n // 2} "
            "cells (its error, roughly) differs from it by " + " | ".join(_errors(check, ref))
            + " (t_1, t_2, t_3 [s] | Δμ_2, Δμ_3).\n\n"
            + table([(j, cache.get(j)) for j in jobs], uniform, ref, args.rtol)
            + "\n\n" + peak_table([(j, cache.get(j)) for j in jobs], uniform, ref, check,
                                   args.rtol))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--n", default=None,
                    help="cells, comma-separated (default: each scene's ladder and EXTRA)")
    ap.add_argument("--tau", default="1e-4")
    ap.add_argument("--beta", default="4")
    ap.add_argument("--cap", default="32")
    ap.add_argument("--faces", default=None, help="default: each scene's (SCENES)")
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--ref-rtol", type=float, default=None,
                    help="the references' rtol (default: --rtol; a looser --rtol then "
                    "measures time and space error together)")
    ap.add_argument("--engine", default="scipy", choices=("scipy", "compiled", "run"),
                    help="the moving mesh under scipy's Radau (this script's right side), "
                    "the package's compiled stzfield.moving (MUSCL only), or the same "
                    "through stzfield.run with grid.spacing = 'moving' (its file included)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None,
                    help="JSON-lines file of results: runs found there are not repeated")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    scenes = args.scenes.split(",")
    bad = [x for x in scenes if x not in SCENES] + [
        x for x in (args.faces or "").split(",") if args.faces and x not in FACES]
    if bad:
        _refuse(f"{', '.join(map(repr, bad))} is not one of the scenes {', '.join(SCENES)} "
                f"or faces {', '.join(FACES)}")
    ranges = [("--tau", args.tau, lambda x: x >= 0, ">= 0 s"),
              ("--beta", args.beta, lambda x: x > 0, "> 0"),
              ("--cap", args.cap, lambda x: x >= 1, ">= 1 (or inf)"),
              ("--rtol", str(args.rtol), lambda x: 0 < x < 1, "in (0, 1)"),
              ("--ref-rtol", str(args.ref_rtol or 1e-8), lambda x: 0 < x < 1, "in (0, 1)"),
              ("--workers", str(args.workers), lambda x: x >= 1, ">= 1")]
    if args.n:
        ranges.append(("--n", args.n, lambda x: x.is_integer() and x >= 2, "integers >= 2"))
    for name, text, ok, allowed in ranges:
        for x in text.split(","):
            try:
                good = ok(float(x))
            except ValueError:
                good = False
            if not good:
                _refuse(f"{name} {x!r}: allowed are {allowed}")
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        _run(args, scenes)
    except KeyboardInterrupt:
        print("band_moving_mesh: interrupted; the runs that finished are in the cache "
              f"({args.cache or 'none given'}), the others are lost", file=sys.stderr)
        raise SystemExit(128 + _SIGNAL[0]) from None


_SIGNAL = [signal.SIGINT]


def _refuse(message):
    """Bad input: one line on stderr, exit status 2, nothing computed or written."""
    print(f"band_moving_mesh: {message}", file=sys.stderr)
    raise SystemExit(2)


def _interrupt(signum, frame):
    _SIGNAL[0] = signum
    raise KeyboardInterrupt


def _worker_start():
    """Workers leave SIGINT to the main process, which terminates them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run(args, scenes):
    cache = Cache(args.cache)  # a damaged file is refused before any compute
    for name in scenes:
        check_grids(name, args)
    for name in scenes:
        print(f"{name}: fixed mesh against layer_rhs, max relative difference "
              f"{check_fixed(name):.2e}")
    print(f"coloured Jacobian against column-by-column differences: {check_jacobian():.1e}")
    print(f"d/dt Σ χ_i Δ_i against Σ Δ_i S_i: {check_conservation():.1e} (relative)")
    with ProcessPoolExecutor(args.workers, initializer=_worker_start) as ex:
        try:
            text = "\n\n".join(run_scene(name, args, cache, ex) for name in scenes)
        except KeyboardInterrupt:  # before the pool's exit waits for its workers
            for child in multiprocessing.active_children():
                child.terminate()
            raise
    print(text)
    if args.out:
        cmd = " ".join(["python benchmarks/band_moving_mesh.py", *sys.argv[1:]])
        Path(args.out).write_text(
            "# A moving mesh for shear bands after the first event\n\nGenerated by "
            f"`{cmd}` on stzfield {stzfield.__version__} (walls: the moving mesh under scipy's "
            "Radau, or compiled (stzfield.moving, RODAS4) or run (the same through "
            "stzfield.run, its output file included) where the row says so, the "
            f"package's rodas4 for the uniform rows; {args.workers} run(s) at a time).\n\n"
            f"{text}\n")


if __name__ == "__main__":
    main()
