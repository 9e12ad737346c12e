"""The measurements of ``stzfield bench``: runs of every method against a reference, the
cost of one kernel call, grid convergence and start-up time (the report is ``report``)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .. import integrators, stepper
from ..diagnostics import first_event, localization
from ..errors import SolverError
from ..integrators.base import integrate
from ..runner import build_model, initial_vector
from ..scene import load_scene, shipped_scenes

SCENARIOS = shipped_scenes()
METHODS = tuple(m for m in integrators.names() if m != "cvode-dense")  # dense: O(N³)
RTOLS = tuple(10.0**-k for k in range(3, 11))
REF_RTOL = 1e-11


def bench_scenes():
    """(name, scene) pairs: homogeneous, vibrated (ρ = 5e-4) and N = 256 shear band, each
    over the shipped scene's whole run (20, 20 and 12 ms)."""
    s = SCENARIOS
    return [
        ("homogeneous", load_scene(s / "paper_fig4_unvibrated.toml")),
        ("vibrated", load_scene(s / "paper_fig4_vibrated.toml", ["effects.vibration.rho=5e-4"])),
        ("shear_band_256", load_scene(s / "shear_band_seeded.toml")),
    ]


# ---------------------------------------------------------------------------------
# running one method
# ---------------------------------------------------------------------------------


def run_method(scene, method, rtol, grid=None, budget=60.0, snapshots=None):
    """Integrate the scene with one registered method. Returns (wall, stats, y_final, μ on
    grid); with ``snapshots`` (times) the full states there are appended to that list.
    ``wall`` leaves out the time spent reading μ on the grid (20001 interpolations took
    as long as a whole loose rodas4 run of the band and hid the methods' differences)."""
    model = build_model(scene)
    y0 = initial_vector(scene, model)
    T = scene["loading.duration"]
    lay = model.layout
    integ = integrators.make(method, model, 0.0, y0, T, rtol, rtol * 1e-3)
    out, snaps = [], []
    snap_t = list(snapshots or [])
    k = 0
    spent = 0.0  # in collect: measuring the run is not part of its cost

    def collect(integ):
        nonlocal k, spent
        c0 = time.perf_counter()
        while snap_t and snap_t[0] <= integ.t:
            snaps.append(integ.interpolate(snap_t.pop(0)))
        if grid is not None:
            while k < len(grid) and grid[k] <= integ.t:
                out.append(lay.mu(integ.interpolate(grid[k]) if grid[k] < integ.t else integ.y))
                k += 1
        spent += time.perf_counter() - c0

    t0 = time.perf_counter()
    if grid is None and snapshots is None:  # a run's own loop (rodas4: compiled steps)
        stepper.integrate(integ, model, wall_limit=budget)
    else:
        integrate(integ, collect, wall_limit=budget)
    wall = time.perf_counter() - t0 - spent
    if snapshots is not None:
        snapshots[:] = snaps
    return wall, dict(integ.stats), integ.y, (np.array(out) if grid is not None else None)


def _errors(res, ref):
    n = ref["n"]
    chi, chi_r = res["y"][:n], ref["y"][:n]
    e = {"final_chi": float(np.max(np.abs(chi - chi_r) / np.abs(chi_r))),
         "final_mu": float(abs(res["y"][n] - ref["y"][n])),
         "series_mu": float(np.max(np.abs(res["mu"] - ref["mu"])))}
    for k in ("t_event", "mu_peak", "stress_drop"):
        e[k] = float(abs(res["events"][k] - ref["events"][k]) / abs(ref["events"][k]))
    return e


def _solve_for_errors(scene, method, rtol, grid, budget, snapshots=None):
    wall, stats, y, _ = run_method(scene, method, rtol, None, budget)
    _, _, y2, mu = run_method(scene, method, rtol, grid, budget, snapshots)
    return {"wall": wall, "stats": stats, "y": y2, "mu": mu, "n": scene["grid.n"],
            "events": first_event(grid, mu)}


# ---------------------------------------------------------------------------------
# cost floor
# ---------------------------------------------------------------------------------


def kernel_costs(scene, states, repeat=None):
    """Seconds per call of the compiled right side, Jacobian, factorisation and solve,
    averaged over ``states`` (taken along the reference run: jammed cells are cheaper
    than flowing ones, so the initial state alone would understate the cost)."""
    from ..linalg import BorderedSystem

    model = build_model(scene)
    n = model.n
    repeat = repeat or max(20, 5000 // n)
    lin = BorderedSystem(n)
    out = np.empty(n + 2)
    f = np.empty(n + 2)

    def clock(fn):
        fn()
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        return (time.perf_counter() - t0) / repeat

    costs = []
    for y in states:
        y = np.ascontiguousarray(y)
        c_rhs = clock(lambda: model.rhs(y, f))
        c_jac = clock(lambda: model.jacobian(y, f))
        J, j_mu = model.jacobian(y, f)
        c_lu = clock(lambda: lin.factor(y, J, j_mu, 1e-7, model.h / model.G_p, model.pdot))
        c_sol = clock(lambda: lin.solve(f, J[4], out))
        costs.append((c_rhs, c_jac, c_lu, c_sol))
    c_rhs, c_jac, c_lu, c_sol = np.mean(costs, axis=0)
    return {"rhs": c_rhs, "jac": c_jac, "factor": c_lu, "solve": c_sol, "n": n,
            "states": len(states)}


# ---------------------------------------------------------------------------------
# the three benchmarks
# ---------------------------------------------------------------------------------


def time_integration(scenes, methods=METHODS, rtols=RTOLS, budget=60.0, npts=20001, log=print):
    results = {}
    for name, scene in scenes:
        grid = np.linspace(0, scene["loading.duration"], npts)
        states = list(np.linspace(0, scene["loading.duration"], 12)[1:-1])
        ref = _solve_for_errors(scene, "rodas4", REF_RTOL, grid, 10 * budget, states)
        ref2 = _solve_for_errors(scene, "radau", REF_RTOL, grid, 10 * budget)
        floor = _errors(ref2, ref)
        costs = kernel_costs(scene, states)
        rows = []
        for method in methods:
            for rtol in rtols:
                row = {"method": method, "rtol": rtol}
                try:
                    res = _solve_for_errors(scene, method, rtol, grid, budget)
                    row.update(status="ok", wall=res["wall"], **res["stats"], **_errors(res, ref))
                except (SolverError, TimeoutError, RuntimeError, ValueError) as err:
                    row.update(status="failed", reason=f"{type(err).__name__}: {err}"[:120])
                rows.append(row)
                log(f"{name:16s} {method:13s} rtol={rtol:.0e} {row['status']:6s} "
                    + (f"wall={row['wall']:.3f}s series_err={row['series_mu']:.2e}"
                       if row["status"] == "ok" else row["reason"]))
        results[name] = {"rows": rows, "floor": floor, "costs": costs,
                         "duration": scene["loading.duration"],
                         "reference": {"rodas4_wall": ref["wall"], "radau_wall": ref2["wall"]}}
    return results


FIRST_EVENT = 6e-3  # [s] the seeded band scene's first slip event is over by then


def space_convergence(ns=(32, 64, 128, 256, 512, 1024, 2048), rtol=1e-9, log=print):
    """Seeded shear band over its whole run (12 ms): max |Δμ(t)| over the run and over its
    first event (t ≤ 6 ms), and the band width at 4.43 ms (during the first event),
    against the finest N."""
    import pde
    from pde.trackers.interrupts import FixedInterrupts

    from ..runner import run

    out = []
    duration = load_scene(SCENARIOS / "shear_band_seeded.toml")["loading.duration"]
    grid = np.linspace(0, duration, round(duration / 1e-6) + 1)
    for n in ns:
        scene = load_scene(SCENARIOS / "shear_band_seeded.toml",
                           [("grid.n", n), ("solver.rtol", rtol),
                            ("solver.atol", rtol * 1e-3), ("output.dt", 1e-3)])
        model = build_model(scene)
        snap = {}
        tracker = pde.trackers.CallbackTracker(
            lambda s, t: snap.setdefault(round(t, 12), (s[0].data.copy(), s[1].data[0])),
            interrupts=FixedInterrupts(list(grid)))
        t0 = time.perf_counter()
        path = run(scene, Path(os.environ.get("TMPDIR", "/tmp")) / f"stz_space_{n}.h5",
                   progress=False, trackers=[tracker], overwrite=True)
        wall = time.perf_counter() - t0
        times = sorted(snap)
        mu = np.array([snap[t][1] for t in times])
        chi_443, mu_443 = snap[min(times, key=lambda t: abs(t - 4.43e-3))]
        width = localization(model.plastic_rate(np.r_[chi_443, mu_443, 0.0]), model.h)[1]
        out.append({"n": n, "wall": wall, "mu": mu, "width": width, "path": str(path)})
        log(f"space N={n:5d} wall={wall:.2f}s width(4.43ms)={width:.5e} m")
    fine = out[-1]
    first = grid <= FIRST_EVENT * (1 + 1e-12)
    for r in out:
        r["err_mu"] = float(np.max(np.abs(r["mu"] - fine["mu"])))
        r["err_mu_first"] = float(np.max(np.abs(r["mu"] - fine["mu"])[first]))
        r["err_width"] = float(abs(r["width"] - fine["width"]))
    for a, b in zip(out[:-2], out[1:-1]):
        for key in ("mu", "mu_first", "width"):
            e1, e2 = a[f"err_{key}"], b[f"err_{key}"]
            a[f"order_{key}"] = math.log2(e1 / e2) if e1 > 0 and e2 > 0 else math.nan
    for r in out:
        del r["mu"]
    return out


def startup_time():
    """Start-up of a whole process running the default scene, for a cold and a warm numba
    cache (a fresh cache directory, then the same again): ``import stzfield`` [s], time to
    the first accepted step [s] (compilation or cache loading included), everything but
    the integration [s], the whole process [s], and the file written per simulated second
    [MB/s] (its default sampling and compression)."""
    import tempfile

    cache = tempfile.mkdtemp(prefix="stzfield-cache-")
    env = dict(os.environ, STZFIELD_CACHE_DIR=cache)
    code = ("import json, time; t0 = time.perf_counter(); import stzfield; "
            "t_import = time.perf_counter() - t0; from stzfield import sampling, stepper; "
            "first = []; orig, chunk = sampling.Sampler.__call__, stepper.Stepper.chunk\n"
            "def call(self, integ):\n"
            "    first or first.append(time.perf_counter() - t0)\n"
            "    return orig(self, integ)\n"
            "def chunked(self, *a):\n"
            "    n = chunk(self, *a)\n"
            "    n and not first and first.append(time.perf_counter() - t0)\n"
            "    return n\n"
            "sampling.Sampler.__call__, stepper.Stepper.chunk = call, chunked\n"
            "p = stzfield.run(None, '{out}', progress=False); "
            "d = stzfield.read_output(p); print(json.dumps([t_import, first[0], "
            "time.perf_counter() - t0 - d['attrs']['solver_wall_time']]))")
    from ..scene import load_scene

    duration = load_scene(None)["loading.duration"]
    res = []
    for k in range(2):
        out = os.path.join(cache, f"s{k}.h5")
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code.format(out=out)], env=env,
                              capture_output=True, text=True, check=True)
        t_import, first, rest = json.loads(proc.stdout)
        res.append({"total": time.perf_counter() - t0, "import": t_import, "first_step": first,
                    "startup_in_process": rest,
                    "file_mb_per_s": os.path.getsize(out) / 1e6 / duration})
    return {"cold": res[0], "warm": res[1]}


def scene_accuracy(paths=None, log=print, preset=None):
    """Every shipped scene (or ``paths``) at its own settings (or at ``preset``'s), over its
    whole duration, with its error estimate (``accuracy.estimate``): per kind of measure
    the largest estimated relative error over its events (absolute for μ(t)), and the wall
    times."""
    import tempfile

    from .. import accuracy
    from ..runner import run

    rows = []
    paths = sorted(SCENARIOS.glob("*.toml")) if paths is None else paths
    with tempfile.TemporaryDirectory(prefix="stzfield-scenes-") as folder:
        for p in paths:
            scene = load_scene(p, [f"solver.preset={preset}"] if preset else ())
            t0 = time.perf_counter()
            out = run(scene, Path(folder) / f"{p.stem}.h5", progress=False, accuracy=False)
            wall = time.perf_counter() - t0
            res = accuracy.estimate(out)
            worst = {}
            for r in res["rows"]:
                q = r["quantity"]
                kind = q.split(" ", 2)[2] if q.startswith("event ") else q
                if kind in ("end_time", "band_center"):
                    continue
                v = r["relative"] if r["relative"] is not None else r["estimate"]
                worst[kind] = max(worst.get(kind, 0.0), v if math.isfinite(v) else math.inf)
            rows.append({"scene": p.stem, "n": scene["grid.n"], "rtol": scene["solver.rtol"],
                         "duration": scene["loading.duration"], "wall": wall,
                         "estimate_wall": res["wall_time"], "worst": worst})
            log(f"{p.stem:30s} N={scene['grid.n']:5d} " + " ".join(
                f"{k}={v:.1e}" for k, v in worst.items()))
    return rows
