"""The report of ``stzfield bench``: markdown tables and work-precision plots from the
measurements (``measure``), or from an earlier run's results.json."""

from __future__ import annotations

import json
import os
import math
import platform
from pathlib import Path

import numpy as np

from .._version import __version__
from .measure import FIRST_EVENT

ERR_KEYS = ("final_chi", "final_mu", "series_mu", "t_event", "mu_peak", "stress_drop")


_OMP = os.environ.get("OMP_NUM_THREADS")  # as the user set it, before CVODE's default


def _machine():
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, " \
           f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, " \
           f"OMP_NUM_THREADS={_OMP or 'unset (so 1 for CVODE)'}"


def equal_error_walls(rows, key, target):
    """Per method, the least wall time among its runs with error <= target (or None)."""
    best = {}
    for r in rows:
        if r["status"] == "ok" and r[key] <= target:
            m = r["method"]
            best[m] = min(best.get(m, math.inf), r["wall"])
    return best


def floor_wall(rows, key, target, costs):
    """A wall time no method of the comparison can beat at error ≤ target: the fewest
    accepted steps any of its runs needed to reach the target × one evaluation of the
    compiled right side (the cheapest kernel call a step can make). Returns (seconds,
    steps) or None if no run reached the target."""
    steps = [r["steps"] for r in rows if r["status"] == "ok" and r[key] <= target]
    return (min(steps) * costs["rhs"], min(steps)) if steps else None


def speedup_lines(res, keys=("series_mu", "final_mu", "t_event"), targets=(1e-3, 1e-5, 1e-7)):
    """Markdown rows: wall time of each method at equal error, relative to rodas4, and the
    floor (``floor_wall``) with rodas4's distance from it."""
    methods = list(dict.fromkeys(r["method"] for r in res["rows"]))
    lines = ["| error measure ≤ target | " + " | ".join(methods)
             + " | floor: fewest steps × one right side | rodas4 / floor |",
             "|---|" + "---|" * (len(methods) + 2)]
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
            fl = floor_wall(res["rows"], key, target, res["costs"])
            cells.append(f"{fl[0]:.3g} s ({fl[1]} steps)" if fl else "—")
            cells.append(f"×{ref / fl[0]:.0f}" if fl and ref else "—")
            lines.append(f"| {key} ≤ {target:.0e} | " + " | ".join(cells) + " |")
    return lines


def write_report(out, ti, space, startup, argv):
    out = Path(out)
    lines = ["# stzfield bench", "", f"Machine: {_machine()}.", "",
             f"Regenerate: `{' '.join(argv)}`", "",
             "Wall times are integration only (after compilation, no output), through the loop "
             "a run uses (`stzfield.stepper.integrate`: rodas4's steps compiled, every other "
             "method's `step()` from Python). `pde-rk` is py-pde's explicit adaptive "
             "Runge–Kutta, driven over fixed intervals of duration/20000 (see "
             "`stzfield/integrators/pde_rk.py`); the space study runs whole `stzfield.run` calls "
             "(with output).", ""]
    for name, res in ti.items():
        c = res["costs"]
        run = f", its whole run: {1e3 * res['duration']:g} ms" if "duration" in res else ""
        lines += [f"## {name} (N = {c['n']}{run})", "",
                  "Kernel costs per call [µs], mean over 10 states of the reference run: right side "
                  "{:.2f}, Jacobian {:.2f}, factorisation {:.2f}, solve {:.2f} (per grid point: "
                  "{:.3f}, {:.3f}, {:.3f}, {:.3f}).".format(
                      *(1e6 * c[k] for k in ("rhs", "jac", "factor", "solve")),
                      *(1e6 * c[k] / (c["n"] + 2) for k in ("rhs", "jac", "factor", "solve"))),
                  "", "Reference disagreement (radau vs rodas4 at rtol 1e-11, the floor): "
                  + ", ".join(f"{k} {res['floor'][k]:.1e}" for k in ERR_KEYS), "",
                  "Least wall time at equal error (a method's fastest run whose error is at or "
                  "below the target; ×: relative to rodas4; —: no run reached it). The floor "
                  "is a time no method here can beat: the fewest accepted steps any run "
                  "needed for the target, at the cost of one right-side call each (no "
                  "Jacobian, no solve, no rejected step, no Python):", "",
                  *speedup_lines(res), "",
                  "| method | rtol | wall [s] | steps | rejected | nfev | njev | "
                  + " | ".join(ERR_KEYS) + " |", "|" + "---|" * (7 + len(ERR_KEYS))]
        for r in res["rows"]:
            if r["status"] == "ok":
                lines.append(f"| {r['method']} | {r['rtol']:.0e} | {r['wall']:.4f} | {r['steps']} | "
                             f"{r.get('rejected', '')} | {r['nfev']} | {r['njev']} | "
                             + " | ".join(f"{r[k]:.1e}" for k in ERR_KEYS) + " |")
            else:
                lines.append(f"| {r['method']} | {r['rtol']:.0e} | failed: {r['reason']} |"
                             + " |" * (4 + len(ERR_KEYS)))
        lines.append("")
    if space:
        lines += ["## Space (seeded shear band over its whole run, errors against the finest N)",
                  "", "max |Δμ(t)| over the whole run and over its first event (t ≤ "
                  f"{FIRST_EVENT * 1e3:g} ms); the "
                  "band width at 4.43 ms, during the first event.", "",
                  "| N | wall [s] | max \\|Δμ\\| | order | max \\|Δμ\\|, first event | order "
                  "| band width at 4.43 ms [m] | \\|Δ width\\| [m] | order |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in space:
            lines.append(f"| {r['n']} | {r['wall']:.2f} | {r['err_mu']:.2e} | "
                         f"{r.get('order_mu', math.nan):.2f} | {r.get('err_mu_first', math.nan):.2e} | "
                         f"{r.get('order_mu_first', math.nan):.2f} | {r['width']:.5e} | "
                         f"{r['err_width']:.2e} | {r.get('order_width', math.nan):.2f} |")
        lines.append("")
    if startup:
        lines += ["## Start-up (the default scene as a whole process)", "",
                  "| numba cache | import stzfield [s] | first accepted step [s] | all but "
                  "integration [s] | whole process [s] | file [MB per simulated s] |",
                  "|---|---|---|---|---|---|"]
        for kind in ("cold", "warm"):
            st = startup[kind]
            lines.append(f"| {kind} | {st.get('import', math.nan):.2f} | "
                         f"{st.get('first_step', math.nan):.2f} | {st['startup_in_process']:.2f} | "
                         f"{st['total']:.2f} | {st.get('file_mb_per_s', math.nan):.3g} |")
        lines.append("")
    (out / "README.md").write_text("\n".join(lines))
    json.dump({"time_integration": ti, "space": space, "startup": startup},
              open(out / "results.json", "w"), indent=1, default=float)


def plot_report(out, ti, space):
    from ..plots import plt, savefig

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
        savefig(fig, out / f"wp_{name}.png", dpi=100)
        fig, ax = plt.subplots(figsize=(6, 4))
        for method in dict.fromkeys(r["method"] for r in res["rows"]):
            ok = [r for r in res["rows"] if r["method"] == method and r["status"] == "ok"
                  and r["series_mu"] > 0]
            if ok:
                ax.loglog([r["nfev"] for r in ok], [r["series_mu"] for r in ok], "o-", ms=3,
                          label=method)
        ax.set(xlabel="right-side evaluations", ylabel="max |Δμ(t)|", title=name)
        ax.legend(fontsize=7)
        savefig(fig, out / f"wp_nfev_{name}.png", dpi=100)
    if space:
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        ns = np.array([r["n"] for r in space[:-1]])
        ax[0].loglog(ns, [r["err_mu"] for r in space[:-1]], "o-", label="max |Δμ|, whole run")
        if "err_mu_first" in space[0]:
            ax[0].loglog(ns, [r["err_mu_first"] for r in space[:-1]], "^-",
                         label="max |Δμ|, first event")
        ax[0].loglog(ns, [r["err_width"] / space[-1]["width"] for r in space[:-1]], "s-",
                     label="|Δ width| / width")
        ax[0].loglog(ns, 1e-1 * (ns / ns[0]) ** -2.0, "k:", label="slope -2")
        ax[0].set(xlabel="N", ylabel="error against N = %d" % space[-1]["n"])
        ax[0].legend(fontsize=8)
        ax[1].loglog([r["n"] for r in space], [r["wall"] for r in space], "o-")
        ax[1].set(xlabel="N", ylabel="wall time [s]")
        savefig(fig, out / "space.png", dpi=100)


def rewrite_report(out="output/bench", argv=("stzfield", "bench")):
    """Rewrite README.md and the plots from an earlier run's results.json."""
    res = json.load(open(Path(out) / "results.json"))
    write_report(out, res["time_integration"], res["space"], res["startup"], argv)
    plot_report(out, res["time_integration"], res["space"])
    return Path(out) / "README.md"


def scene_accuracy_report(rows, argv, preset=None) -> str:
    """Markdown of ``measure.scene_accuracy``."""
    kinds = ["time", "peak_mu", "stress_drop", "peak_slip_rate", "duration", "band_width",
             "mu(t) max", "final chi max rel"]
    settings = (f"at the `{preset}` preset (its rtol and atol; its grid.n where the scene "
                "has diffusion)" if preset else "at its own settings")
    lines = ["# Shipped scenes: estimated error over their whole run"
             + (f", preset {preset}" if preset else ""), "",
             f"Regenerate: `{' '.join(argv)}` ({_machine()}, stzfield {__version__}). Each "
             f"scene {settings}; errors estimated from companion runs at rtol/10 and on 2N cells "
             "(`stzfield.accuracy`). Per kind of event measure, the largest relative error over "
             "the scene's events; μ(t): max |Δμ| (absolute); final χ: max relative error.", "",
             "| scene | N | rtol | run [s] | estimate [s] | " + " | ".join(kinds) + " |",
             "|" + "---|" * (5 + len(kinds))]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['n']} | {r['rtol']:.0e} | {r['wall']:.2f} | "
                     f"{r['estimate_wall']:.2f} | " + " | ".join(
                         f"{r['worst'][k]:.1e}" if k in r["worst"] else "—" for k in kinds) + " |")
    return "\n".join(lines) + "\n"
