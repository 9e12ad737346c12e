"""What accuracy costs in time: ``stzfield bench`` (``run_bench()``).

Three measurements, written as a markdown report and PNG plots to ``output/bench/``:

1. Time integration (work-precision). For each bench scene and each method, rtol is
   swept from 1e-3 to 1e-10 (atol = 1e-3 rtol). Every run is timed alone (integration
   only, after compilation), then repeated with output on a fixed grid of times. Errors
   are taken against a reference (rodas4 at rtol 1e-11), and the disagreement of a
   second reference (radau at 1e-11) is drawn as the floor. Error measures: the final state
   (max relative error in χ(z) and the absolute error in μ), the whole time series (max
   |Δμ| on the grid), and the event metrics (time of the first slip event, its peak μ and
   its stress drop). A run that fails or exceeds its wall-time budget shows as a missing
   point, and the reason is in the table.
2. Space: error and wall time against N for the seeded shear band, errors against the
   finest grid, with the observed order of convergence.
3. Cost floor: the measured cost of one right-side evaluation, one Jacobian, one
   factorisation and one linear solve per grid point. Each run's wall time is divided by
   (its counts × those costs): how far each method is from the compiled limit.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .diagnostics import localization, stress_events
from .runner import build_model, initial_vector
from .scene import load_scene
from . import integrators
from .errors import SolverError
from .integrators.base import integrate

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
METHODS = tuple(m for m in integrators.names() if m != "cvode-dense")  # dense: O(N³)
RTOLS = tuple(10.0**-k for k in range(3, 11))
REF_RTOL = 1e-11


def bench_scenes():
    """(name, scene) pairs: homogeneous, vibrated and N = 256 shear band, each over a
    window that contains slip events."""
    s = SCENARIOS
    return [
        ("homogeneous", load_scene(s / "paper_fig4_unvibrated.toml", ["loading.duration=0.01"])),
        ("vibrated", load_scene(s / "paper_fig4_vibrated.toml",
                                ["loading.duration=0.01", "effects.vibration.rho=5e-4"])),
        ("shear_band_256", load_scene(s / "shear_band_seeded.toml", ["loading.duration=0.006"])),
    ]


# ---------------------------------------------------------------------------------
# running one method
# ---------------------------------------------------------------------------------


def _integrate(scene, method, rtol, grid=None, budget=60.0, snapshots=None):
    """Integrate the scene with one registered method. Returns (wall, stats, y_final, μ on
    grid); with ``snapshots`` (times) the full states there are appended to that list."""
    model = build_model(scene)
    y0 = initial_vector(scene, model)
    T = scene["loading.duration"]
    lay = model.layout
    integ = integrators.make(method, model, 0.0, y0, T, rtol, rtol * 1e-3)
    out, snaps = [], []
    snap_t = list(snapshots or [])
    k = 0

    def collect(integ):
        nonlocal k
        while snap_t and snap_t[0] <= integ.t:
            snaps.append(integ.interpolate(snap_t.pop(0)))
        if grid is not None:
            while k < len(grid) and grid[k] <= integ.t:
                out.append(lay.mu(integ.interpolate(grid[k]) if grid[k] < integ.t else integ.y))
                k += 1

    t0 = time.perf_counter()
    integrate(integ, collect, wall_limit=budget)
    wall = time.perf_counter() - t0
    if snapshots is not None:
        snapshots[:] = snaps
    return wall, dict(integ.stats), integ.y, (np.array(out) if grid is not None else None)


def event_metrics(t, mu):
    """First slip event time (parabolic refinement of the sampled peak), peak μ, stress drop."""
    peaks, mins = stress_events(t, mu)
    if peaks.size == 0:
        return dict(t_event=math.nan, mu_peak=math.nan, stress_drop=math.nan)
    drops = mu[peaks] - mu[mins]
    j = int(np.flatnonzero(drops >= 0.5 * drops.max())[0])
    i = peaks[j]
    a, b, c = mu[i - 1], mu[i], mu[i + 1]
    den = a - 2 * b + c
    shift = 0.5 * (a - c) / den if den != 0 else 0.0
    dt = t[1] - t[0]
    return dict(t_event=t[i] + shift * dt, mu_peak=b - 0.25 * (a - c) * shift,
                stress_drop=mu[i] - mu[mins[j]])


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
    wall, stats, y, _ = _integrate(scene, method, rtol, None, budget)
    _, _, y2, mu = _integrate(scene, method, rtol, grid, budget, snapshots)
    return {"wall": wall, "stats": stats, "y": y2, "mu": mu, "n": scene["grid.n"],
            "events": event_metrics(grid, mu)}


# ---------------------------------------------------------------------------------
# cost floor
# ---------------------------------------------------------------------------------


def kernel_costs(scene, states, repeat=None):
    """Seconds per call of the compiled right side, Jacobian, factorisation and solve,
    averaged over ``states`` (taken along the reference run: jammed cells are cheaper
    than flowing ones, so the initial state alone would understate the cost)."""
    from .linalg import BorderedSystem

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
        J, dmu = model.jacobian(y, f)
        c_lu = clock(lambda: lin.factor(y, J, dmu, 1e-7, model.h / model.G_p))
        c_sol = clock(lambda: lin.solve(f, J[4], out))
        costs.append((c_rhs, c_jac, c_lu, c_sol))
    c_rhs, c_jac, c_lu, c_sol = np.mean(costs, axis=0)
    return {"rhs": c_rhs, "jac": c_jac, "factor": c_lu, "solve": c_sol, "n": n,
            "states": len(states)}


def cost_floor(stats, costs):
    """Wall time the run's counts would take with the compiled kernels alone."""
    nsolve = stats.get("nsolve") or stats["nfev"]
    n_rhs = max(stats["nfev"] - stats["njev"], 0)
    return (n_rhs * costs["rhs"] + stats["njev"] * costs["jac"] + stats["nlu"] * costs["factor"]
            + nsolve * costs["solve"])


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
                    fl = cost_floor(res["stats"], costs)
                    row["cost_floor"] = fl
                    row["floor_ratio"] = res["wall"] / fl if fl > 0 else math.nan
                except (SolverError, TimeoutError, RuntimeError, ValueError) as err:
                    row.update(status="failed", reason=f"{type(err).__name__}: {err}"[:120])
                rows.append(row)
                log(f"{name:16s} {method:13s} rtol={rtol:.0e} {row['status']:6s} "
                    + (f"wall={row['wall']:.3f}s series_err={row['series_mu']:.2e}"
                       if row["status"] == "ok" else row["reason"]))
        results[name] = {"rows": rows, "floor": floor, "costs": costs,
                         "reference": {"rodas4_wall": ref["wall"], "radau_wall": ref2["wall"]}}
    return results


def space_convergence(ns=(32, 64, 128, 256, 512, 1024, 2048), rtol=1e-9, log=print):
    """Seeded shear band: μ(t) and the band width at 4.43 ms against the finest N."""
    import pde
    from pde.trackers.interrupts import FixedInterrupts

    from .runner import run

    out = []
    grid = np.linspace(0, 0.006, 6001)
    for n in ns:
        scene = load_scene(SCENARIOS / "shear_band_seeded.toml",
                           [("grid.n", n), ("loading.duration", 0.006), ("solver.rtol", rtol),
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
    for r in out:
        r["err_mu"] = float(np.max(np.abs(r["mu"] - fine["mu"])))
        r["err_width"] = float(abs(r["width"] - fine["width"]))
    for a, b in zip(out[:-2], out[1:-1]):
        a["order_mu"] = math.log2(a["err_mu"] / b["err_mu"]) if b["err_mu"] > 0 else math.nan
        a["order_width"] = (math.log2(a["err_width"] / b["err_width"])
                            if b["err_width"] > 0 and a["err_width"] > 0 else math.nan)
    for r in out:
        del r["mu"]
    return out


def startup_time(scene_path=None):
    """Seconds from process start until the integration starts, for a cold and a warm
    numba cache (a fresh cache directory, then the same again)."""
    import tempfile

    cache = tempfile.mkdtemp(prefix="stzfield-cache-")
    env = dict(os.environ, STZFIELD_CACHE_DIR=cache)
    code = ("import time; t0 = time.perf_counter(); import stzfield; "
            "p = stzfield.run(None, '{out}', progress=False); "
            "d = stzfield.read_output(p); "
            "print(time.perf_counter() - t0 - d['attrs']['solver_wall_time'])")
    res = []
    for k in range(2):
        out = os.path.join(cache, f"s{k}.h5")
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", code.format(out=out)], env=env,
                              capture_output=True, text=True, check=True)
        res.append({"total": time.perf_counter() - t0, "startup_in_process": float(proc.stdout)})
    return {"cold": res[0], "warm": res[1]}


# ---------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------

ERR_KEYS = ("final_chi", "final_mu", "series_mu", "t_event", "mu_peak", "stress_drop")


def _machine():
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, " \
           f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"


def equal_error_walls(rows, key, target):
    """Per method, the least wall time among its runs with error <= target (or None)."""
    best = {}
    for r in rows:
        if r["status"] == "ok" and r[key] <= target:
            m = r["method"]
            best[m] = min(best.get(m, math.inf), r["wall"])
    return best


def speedup_lines(res, keys=("series_mu", "final_mu", "t_event"), targets=(1e-3, 1e-5, 1e-7)):
    """Markdown rows: wall time of each method at equal error, relative to rodas4."""
    methods = list(dict.fromkeys(r["method"] for r in res["rows"]))
    lines = ["| error measure ≤ target | " + " | ".join(methods) + " |",
             "|---|" + "---|" * len(methods)]
    for key in keys:
        for target in targets:
            best = equal_error_walls(res["rows"], key, target)
            ref = best.get("rodas4")
            cells = []
            for m in methods:
                if m not in best:
                    cells.append("—")
                elif ref:
                    cells.append(f"{best[m]:.3g} s (×{best[m] / ref:.1f})")
                else:
                    cells.append(f"{best[m]:.3g} s")
            lines.append(f"| {key} ≤ {target:.0e} | " + " | ".join(cells) + " |")
    return lines


def write_report(out, ti, space, startup, argv):
    out = Path(out)
    lines = ["# stzfield bench", "", f"Machine: {_machine()}.", "",
             f"Regenerate: `{' '.join(argv)}`", "",
             "Wall times are integration only (after compilation, no output). `pde-rk` is "
             "py-pde's explicit adaptive Runge–Kutta. Its accuracy pass stops at every "
             "output time, because py-pde's trackers truncate its steps there, so its errors "
             "reflect the output grid more than its tolerance.", ""]
    for name, res in ti.items():
        c = res["costs"]
        lines += [f"## {name} (N = {c['n']})", "",
                  "Kernel costs per call [µs], mean over 10 states of the reference run: right side "
                  "{:.2f}, Jacobian {:.2f}, factorisation {:.2f}, solve {:.2f} (per grid point: "
                  "{:.3f}, {:.3f}, {:.3f}, {:.3f}).".format(
                      *(1e6 * c[k] for k in ("rhs", "jac", "factor", "solve")),
                      *(1e6 * c[k] / (c["n"] + 2) for k in ("rhs", "jac", "factor", "solve"))),
                  "", "Reference disagreement (radau vs rodas4 at rtol 1e-11, the floor): "
                  + ", ".join(f"{k} {res['floor'][k]:.1e}" for k in ERR_KEYS), "",
                  "Least wall time at equal error (a method's fastest run whose error is at or "
                  "below the target; ×: relative to rodas4; —: no run reached it):", "",
                  *speedup_lines(res), "",
                  "| method | rtol | wall [s] | steps | nfev | njev | " + " | ".join(ERR_KEYS)
                  + " | wall / cost floor |", "|" + "---|" * (7 + len(ERR_KEYS))]
        for r in res["rows"]:
            if r["status"] == "ok":
                lines.append(f"| {r['method']} | {r['rtol']:.0e} | {r['wall']:.4f} | {r['steps']} | "
                             f"{r['nfev']} | {r['njev']} | "
                             + " | ".join(f"{r[k]:.1e}" for k in ERR_KEYS)
                             + f" | {r['floor_ratio']:.1f} |")
            else:
                lines.append(f"| {r['method']} | {r['rtol']:.0e} | failed: {r['reason']} |"
                             + " |" * (4 + len(ERR_KEYS)))
        lines.append("")
    if space:
        lines += ["## Space (seeded shear band, errors against the finest N)", "",
                  "| N | wall [s] | max \\|Δμ\\| | band width at 4.43 ms [m] | \\|Δ width\\| [m] "
                  "| order μ | order width |", "|---|---|---|---|---|---|---|"]
        for r in space:
            lines.append(f"| {r['n']} | {r['wall']:.2f} | {r['err_mu']:.2e} | {r['width']:.5e} | "
                         f"{r['err_width']:.2e} | {r.get('order_mu', math.nan):.2f} | "
                         f"{r.get('order_width', math.nan):.2f} |")
        lines.append("")
    if startup:
        lines += ["## Start-up (process start to first step, default scene)", "",
                  f"cold numba cache: {startup['cold']['startup_in_process']:.2f} s, warm cache: "
                  f"{startup['warm']['startup_in_process']:.2f} s (whole process: "
                  f"{startup['cold']['total']:.2f} s and {startup['warm']['total']:.2f} s)", ""]
    (out / "README.md").write_text("\n".join(lines))
    json.dump({"time_integration": ti, "space": space, "startup": startup},
              open(out / "results.json", "w"), indent=1, default=float)


def plot_report(out, ti, space):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    for name, res in ti.items():
        fig, axes = plt.subplots(2, 3, figsize=(13, 7))
        for ax, key in zip(axes.ravel(), ERR_KEYS):
            for method in dict.fromkeys(r["method"] for r in res["rows"]):
                ok = [r for r in res["rows"] if r["method"] == method and r["status"] == "ok"
                      and r[key] > 0]
                if ok:
                    ax.loglog([r["wall"] for r in ok], [r[key] for r in ok], "o-", ms=3,
                              label=method)
            if res["floor"][key] > 0:
                ax.axhline(res["floor"][key], color="k", ls=":", lw=1)
            ax.set(title=key, xlabel="wall time [s]", ylabel="error")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"work-precision: {name} (dotted: reference disagreement)")
        fig.tight_layout()
        fig.savefig(out / f"wp_{name}.png", dpi=100)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(6, 4))
        for method in dict.fromkeys(r["method"] for r in res["rows"]):
            ok = [r for r in res["rows"] if r["method"] == method and r["status"] == "ok"
                  and r["series_mu"] > 0]
            if ok:
                ax.loglog([r["nfev"] for r in ok], [r["series_mu"] for r in ok], "o-", ms=3,
                          label=method)
        ax.set(xlabel="right-side evaluations", ylabel="max |Δμ(t)|", title=name)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"wp_nfev_{name}.png", dpi=100)
        plt.close(fig)
    if space:
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        ns = np.array([r["n"] for r in space[:-1]])
        ax[0].loglog(ns, [r["err_mu"] for r in space[:-1]], "o-", label="max |Δμ|")
        ax[0].loglog(ns, [r["err_width"] / space[-1]["width"] for r in space[:-1]], "s-",
                     label="|Δ width| / width")
        ax[0].loglog(ns, 1e-1 * (ns / ns[0]) ** -2.0, "k:", label="slope -2")
        ax[0].set(xlabel="N", ylabel="error against N = %d" % space[-1]["n"])
        ax[0].legend(fontsize=8)
        ax[1].loglog([r["n"] for r in space], [r["wall"] for r in space], "o-")
        ax[1].set(xlabel="N", ylabel="wall time [s]")
        fig.tight_layout()
        fig.savefig(out / "space.png", dpi=100)
        plt.close(fig)


def rewrite_report(out="output/bench", argv=("stzfield", "bench")):
    """Rewrite README.md and the plots from an earlier run's results.json."""
    res = json.load(open(Path(out) / "results.json"))
    write_report(out, res["time_integration"], res["space"], res["startup"], argv)
    plot_report(out, res["time_integration"], res["space"])
    return Path(out) / "README.md"


def run_bench(out="output/bench", methods=METHODS, rtols=RTOLS, scenes=None, space_ns=None,
              budget=60.0, startup=True, argv=("stzfield", "bench")):
    """Run the benchmarks and write ``out``/README.md, results.json and the plots."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = bench_scenes() if scenes is None else scenes
    ti = time_integration(scenes, methods, rtols, budget)
    space = space_convergence(space_ns) if space_ns else []
    st = startup_time() if startup else None
    write_report(out, ti, space, st, argv)
    plot_report(out, ti, space)
    return out / "README.md"
