"""Regenerate the paper's Figs. 1, 3, 4 and 5 from shipped scenes: ``reproduce()``.

- Fig. 1: steady compactivity χ^ss against loading rate v at p = 10 MPa for several ρ,
  every branch (``steady.steady_states``).
- Fig. 3: ``scenarios/paper_fig3_p45.toml`` swept over p = 45, 50 MPa.
- Fig. 4: ``scenarios/paper_fig4_vibrated.toml`` swept over ρ = 0 … 1.5e-3.
- Fig. 5: the same scene swept over ``FIG5_RHO``; clock advance (against ρ = 0), slip
  duration, peak slip rate, slip and creep distance per cycle (``diagnostics``).

Everything lands in ``output/paper/``; Fig. 5's table also as markdown (fig5.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import plot_compare, plt, savefig
from .scene import load_scene, shipped_scenes
from .sweep import read_summary, sweep

SCENARIOS = shipped_scenes()
FIG1_RHO = (0.0, 1e-4, 5e-4, 1e-3, 2e-3)
FIG4_RHO = (0.0, 2.5e-4, 5e-4, 1e-3, 1.5e-3)
FIG5_RHO = (0.0, 1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3, 1.25e-3, 1.5e-3, 2e-3)


def figure1(out: Path, scenarios=SCENARIOS, rhos=FIG1_RHO, n_rates=61) -> Path:
    """χ^ss(v) at p = 10 MPa (paper Fig. 1), all steady branches."""
    from .runner import build_model
    from .steady import steady_states

    scene = load_scene(scenarios / "paper_fig4_vibrated.toml", [("loading.p", 10e6)])
    model = build_model(scene)
    v = np.geomspace(1e-6, 10, n_rates)
    fig, ax = plt.subplots(figsize=(6, 4))
    rows = []
    for rho in rhos:
        pts = [(vi, c) for vi in v for c, _ in steady_states(model, vi, rho=rho)]
        if pts:
            pv, pc = np.array(pts).T
            ax.semilogx(pv, pc, ".", ms=3, label=f"ρ = {rho:g}")
        rows += [(rho, vi, c) for vi, c in pts]
    ax.set(xlabel="loading rate v [m/s]", ylabel="steady compactivity χ^ss",
           title="steady states, p = 10 MPa (paper Fig. 1)")
    ax.legend(fontsize=8)
    path = savefig(fig, out / "fig1.png", dpi=110)
    np.savetxt(out / "fig1.csv", np.array(rows), delimiter=",", header="rho,v_m_per_s,chi_ss")
    return path


def _cases(summary):
    return [r for r in read_summary(summary) if r["status"] == "complete"]


def figure3(out: Path, scenarios=SCENARIOS, **kw) -> Path:
    scene = load_scene(scenarios / "paper_fig3_p45.toml")
    summary = sweep(scene, {"loading.p": [45e6, 50e6]}, out / "fig3_sweep", overwrite=True, **kw)
    return plot_compare([r["path"] for r in _cases(summary)], out / "fig3.png", overwrite=True)


def figure4(out: Path, scenarios=SCENARIOS, rhos=FIG4_RHO, **kw) -> Path:
    scene = load_scene(scenarios / "paper_fig4_vibrated.toml")
    summary = sweep(scene, {"effects.vibration.rho": list(rhos)}, out / "fig4_sweep",
                    overwrite=True, **kw)
    return plot_compare([r["path"] for r in _cases(summary)], out / "fig4.png", overwrite=True)


def figure5(out: Path, scenarios=SCENARIOS, rhos=FIG5_RHO, **kw) -> tuple[Path, Path]:
    scene = load_scene(scenarios / "paper_fig4_vibrated.toml")
    summary = sweep(scene, {"effects.vibration.rho": list(rhos)}, out / "fig5_sweep",
                    overwrite=True, **kw)
    rows = sorted(_cases(summary), key=lambda r: r["effects.vibration.rho"])
    rho = np.array([r["effects.vibration.rho"] for r in rows])
    get = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    fig, ax = plt.subplots(2, 2, figsize=(9, 6))
    ax[0, 0].plot(rho, get("clock_advance") * 1e3, "o-")
    ax[0, 0].set(ylabel="clock advance [ms]", title="(a)")
    ax[0, 1].plot(rho, get("slip_duration") * 1e3, "o-")
    ax[0, 1].set(ylabel="slip duration [ms]", title="(b)")
    ax[1, 0].semilogy(rho, get("peak_slip_rate"), "o-")
    ax[1, 0].axhline(scene["loading.v"], color="k", ls=":", lw=1)
    ax[1, 0].set(ylabel="peak slip rate [m/s]", title="(c)", xlabel="ρ")
    ax[1, 1].plot(rho, get("slip_distance") * 1e3, "D-", label="slip phase")
    ax[1, 1].plot(rho, get("creep_distance") * 1e3, "v--", label="stick phase (creep)")
    ax[1, 1].set(ylabel="distance per cycle [mm]", title="(d)", xlabel="ρ")
    ax[1, 1].legend(fontsize=8)
    png = savefig(fig, out / "fig5.png", dpi=110)
    lines = ["| ρ | first event [ms] | clock advance [ms] | events in 20 ms | slip duration [ms] "
             "| peak slip rate [m/s] | slip / cycle [mm] | creep / cycle [mm] | steady sliding |",
             "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['effects.vibration.rho']:g} | {r['first_event_time'] * 1e3:.3f} | "
            f"{r['clock_advance'] * 1e3:.3f} | {r['n_events']} | {r['slip_duration'] * 1e3:.3f} | "
            f"{r['peak_slip_rate']:.3g} | {r['slip_distance'] * 1e3:.4f} | "
            f"{r['creep_distance'] * 1e3:.4f} | {'yes' if r['steady_sliding'] else 'no'} |")
    md = out / "fig5.md"
    md.write_text("\n".join(lines) + "\n")
    return png, md


QUICK = {"fig1": dict(rhos=(0.0, 1e-3), n_rates=13), "fig4": dict(rhos=(0.0, 1e-3)),
         "fig5": dict(rhos=(0.0, 5e-4, 1e-3))}


def reproduce(out_dir="output/paper", scheduler=None, n_workers=2, progress=True,
              quick=False) -> list[Path]:
    """Write Figs. 1, 3, 4 and 5 (PNGs, sweep tables) into ``out_dir``; ``quick``: with
    fewer intensities and rates (``QUICK``, a smoke test of the whole chain)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(scheduler=scheduler, n_workers=n_workers, progress=progress)
    q = QUICK if quick else {"fig1": {}, "fig4": {}, "fig5": {}}
    return [figure1(out, **q["fig1"]), figure3(out, **kw), figure4(out, **q["fig4"], **kw),
            *figure5(out, **q["fig5"], **kw)]
