"""Lab-style results: steady-state friction curves, velocity steps, slide-hold-slide.

- ``steady_curve``: μ_ss(v) and χ_ss(v) of every steady branch (``steady.steady_states``),
  with the steady-state rate dependence a - b = dμ_ss/d ln v of the most stable branch.
- ``velocity_step``: the load point steps from v0 to v1 at t_step. From the run: μ_ss0
  (before the step), the peak μ after it, μ_ss1 (the end of the run), the direct effect
  a = (μ_peak - μ_ss0)/ln(v1/v0), the apparent a - b = (μ_ss1 - μ_ss0)/ln(v1/v0) and the
  evolution distance d_c [m]: the slip from the peak until μ - μ_ss1 has fallen to 1/e of
  μ_peak - μ_ss1 (rate-and-state conventions, e.g. Marone 1998, Annu. Rev. Earth Planet.
  Sci. 26, 643). With a finite stiffness the peak is lowered by the machine's elasticity,
  as in a lab; it is reported with k.
- ``slide_hold_slide``: sliding at v, held at v = 0 for each hold time, re-sheared at v
  for ``reshear`` seconds after each hold (one run): Δμ_peak = peak μ on re-shear - μ
  before the hold (the healing), and the relaxation μ_before - μ at the end of the hold.
  A re-shear too short for μ to climb back to μ_before has no Δμ_peak (NaN, and the row
  says so) rather than a negative one.

Each protocol is one run into its own file. Run again on the same folder, a complete file
of the same protocol and scene is read instead of recomputed, and an interrupted one is
resumed from its checkpoint (``runner.existing_run``, as sweep cases); anything else
there is replaced only with ``overwrite``.

A homogeneous scene (grid.n = 1) starts exactly at its steady state at v0, so the step
sees no start-up transient; a layer starts from its own initial profile (a seeded band
forms first) and μ_ss0 is the mean μ over the last tenth before the step.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import OutputError, SceneError
from .loading import stiffness
from .scene import Scene


def steady_curve(scene: Scene, v, rho=None) -> dict:
    """μ_ss and χ_ss [-] at each v [m/s]: ``branches`` (v, χ_ss, μ_ss) rows of every branch;
    ``v``, ``chi``, ``mu`` of the most stable branch and its ``a_minus_b`` (centred
    differences in ln v)."""
    _fixed_grid(scene)
    from .stability import Analysis, first_branch, positive_values

    v = positive_values(v, "v [m/s]")
    an = Analysis(scene)
    rows, best = [], []
    for x in v:
        bs = an.branches(v=x, rho=rho)
        rows += [(x, b.chi, b.mu) for b in bs]
        b = first_branch(bs)
        best.append((b.chi, b.mu) if b else (np.nan, np.nan))
    chi, mu = np.array(best).T.reshape(2, -1)
    amb = np.gradient(mu, np.log(v)) if v.size > 2 else np.full(v.size, np.nan)
    return {"v": v, "chi": chi, "mu": mu, "a_minus_b": amb, "branches": np.array(rows)}


def _start(scene: Scene, v0: float) -> list:
    """Overrides that hold p and the vibration constant and remove a sinusoid (the protocol
    is the only change of the loading), and start a homogeneous scene at its steady state
    at v0."""
    over = [("loading.p_schedule", "constant"), ("loading.oscillation_amplitude", 0.0)]
    if scene["effects.vibration.enabled"]:
        over.append(("effects.vibration.schedule", "always"))
    if scene["grid.n"] > 1:
        return over
    from .stability import Analysis, first_branch

    b = first_branch(Analysis(scene).branches(v=v0))
    if b is None:
        raise SceneError(f"scene key 'loading.v' = {v0!r}: no steady state at this rate")
    return [*over, ("initial.chi", b.chi), ("initial.mu", b.mu), ("initial.profile", "uniform")]


def _fixed_grid(scene):
    from .runner import fixed_grid_only

    fixed_grid_only(scene, "a lab protocol")


def _check_positive(key, x):
    if not (isinstance(x, (int, float)) and math.isfinite(x) and x > 0):
        raise SceneError(f"{key} = {x!r}: must be a finite number > 0")


def _run(scene: Scene, over: list, out, progress: bool, overwrite: bool) -> dict:
    """The data of the protocol run ``scene`` + ``over`` in ``out``: read if a complete
    file of it is there, resumed if an interrupted one is, else run."""
    from .output import read_output
    from .runner import existing_run, run

    out = Path(out)
    over = [*over, ("output.profile_dt", 0.0)]  # the protocols read χ(t) of every sample
    action, reason = existing_run(out, scene.derive(over))
    if action == "reuse":
        return read_output(out)
    if action == "estimate":
        from .accuracy import after_run

        after_run(out)
        return read_output(out)
    if action == "resume":
        return read_output(run(resume=out, progress=progress))
    if action == "fail":
        raise OutputError(f"{reason.removeprefix('OutputError: ')}; remove it or use another "
                          "folder (-o)")
    if action == "force" and not overwrite:
        raise OutputError(f"'{out}' holds a run of other protocol options or another scene "
                          f"({reason}); pass --force to replace it, or use another folder (-o)")
    return read_output(run(scene, out, overrides=over, progress=progress,
                           overwrite=overwrite))


def velocity_step(scene: Scene, v1: float, out, t_step=None, duration=None,
                  progress=False, overwrite=False) -> dict:
    """Step the load-point velocity from loading.v to v1 [m/s] at t_step [s] (default:
    a third of the duration) and measure the response (module docstring); the run is
    written to ``out`` (reused or resumed there if it is the same run, another stzfield
    file replaced only with ``overwrite``)."""
    _fixed_grid(scene)
    v0 = scene["loading.v"]
    T = duration or scene["loading.duration"]
    t_step = T / 3 if t_step is None else t_step
    for key, x in (("v1 (--to)", v1), ("t_step (--at)", t_step),
                   ("duration (loading.duration)", T)):
        _check_positive(key, x)
    if not v0 > 0:
        raise SceneError(f"scene key 'loading.v' = {v0!r}: a velocity step starts from v > 0")
    if not (1e-9 * T <= t_step <= T * (1 - 1e-9)):
        raise SceneError(f"t_step (--at) = {t_step!r} s: the step must lie within the run, at "
                         f"least 1e-9 × loading.duration = {1e-9 * T:.3g} s from its start and "
                         f"its end ({T!r} s)")
    if v1 == v0 or not abs(v1) <= 100:
        raise SceneError(f"v1 (--to) = {v1!r} m/s: must differ from loading.v = {v0!r} m/s "
                         "and lie within ±100 m/s")
    over = [*_start(scene, v0), ("loading.schedule", "steps"),
            ("loading.points", [[t_step, v1]]), ("loading.duration", T)]
    d = _run(scene, over, out, progress, overwrite)
    t, mu, slip = d["t"], d["mu"], d["slip"]
    before = np.flatnonzero(t < t_step)
    mu0 = float(mu[before[-max(1, before.size // 10):]].mean())
    after = np.flatnonzero(t >= t_step)
    sign = 1.0 if v1 > v0 else -1.0  # the direct effect is a rise on a step up, a drop down
    ip = after[np.argmax(sign * mu[after])]
    mu1 = float(mu[-1])
    j = np.flatnonzero(sign * (mu[ip:] - mu1) <= sign * (mu[ip] - mu1) / math.e)
    dc = float(slip[ip + j[0]] - slip[ip]) if j.size and sign * (mu[ip] - mu1) > 0 else math.nan
    ln = math.log(v1 / v0)
    k = stiffness(scene)
    late = mu[t >= t[-1] - 0.1 * (t[-1] - t_step)]
    return {"v0": v0, "v1": v1, "t_step": t_step, "stiffness": k, "mu_ss0": mu0,
            "mu_peak": float(mu[ip]), "mu_ss1": mu1, "direct_effect": (mu[ip] - mu0) / ln,
            "a_minus_b": (mu1 - mu0) / ln, "evolution_distance": dc,
            "settled": bool(np.ptp(late) < 1e-3 * abs(mu1)),
            "data": d}


def slide_hold_slide(scene: Scene, holds, out, reshear=None, hold_v=0.0,
                     progress=False, overwrite=False) -> dict:
    """Holds of ``holds`` [s] at load-point velocity ``hold_v`` [m/s] (0: a true hold),
    each followed by ``reshear`` [s] (default: loading.duration) at loading.v, in one run
    written to ``out`` (module docstring). Returns ``rows`` (hold, Δμ_peak, relaxation,
    χ change over the hold) and the run's data."""
    _fixed_grid(scene)
    v = scene["loading.v"]
    reshear = scene["loading.duration"] if reshear is None else reshear
    _check_positive("reshear (--reshear)", reshear)
    for h in holds:
        _check_positive("hold time (--holds)", h)
    holds = [float(h) for h in holds]
    if not v > 0:
        raise SceneError(f"scene key 'loading.v' = {v!r}: slide-hold-slide slides at v > 0")
    if not (math.isfinite(hold_v) and 0 <= hold_v < v):
        raise SceneError(f"hold_v = {hold_v!r}: must be >= 0 and below loading.v = {v!r} m/s")
    t0, pts = reshear, []
    for h in holds:
        pts += [[t0, hold_v], [t0 + h, v]]
        t0 += h + reshear
    if t0 > 1e6:
        raise SceneError(f"holds (--holds) and reshear (--reshear): the protocol would last "
                         f"{t0:.4g} s; at most 1e6 s")
    short = min([reshear, *holds])
    if short < 1e-9 * t0:
        raise SceneError(f"{'reshear (--reshear)' if short == reshear else 'hold time (--holds)'}"
                         f" = {short!r} s: at least 1e-9 × the protocol's duration "
                         f"({t0:.4g} s)")
    over = [*_start(scene, v), ("loading.schedule", "steps"), ("loading.points", pts),
            ("loading.duration", t0)]
    d = _run(scene, over, out, progress, overwrite)
    t, mu, chi = d["t"], d["mu"], d["chi"]
    rows = []
    for h, (a, b) in zip(holds, zip(pts[0::2], pts[1::2])):
        i0 = np.searchsorted(t, a[0]) - 1
        i1 = np.searchsorted(t, b[0]) - 1
        re = (t >= b[0]) & (t <= b[0] + reshear)
        back = bool(mu[re].max() >= mu[i0] - 1e-9 * max(1.0, abs(mu[i0])))
        rows.append({"hold": h, "mu_before": float(mu[i0]), "mu_end_of_hold": float(mu[i1]),
                     "delta_mu_peak": float(mu[re].max() - mu[i0]) if back else math.nan,
                     "reshear_long_enough": back,
                     "relaxation": float(mu[i0] - mu[i1]),
                     "delta_chi_hold": float(np.average(chi[i1] - chi[i0], weights=d["dz"]))})
    return {"rows": rows, "data": d, "points": pts}


def report(rows: list[dict], columns: dict) -> str:
    """A markdown table of ``rows`` with ``columns`` (key → header)."""
    head = "| " + " | ".join(columns.values()) + " |\n|" + "---|" * len(columns)
    body = ["| " + " | ".join(f"{r[k]:.5g}" if isinstance(r[k], float) else str(r[k])
                              for k in columns) + " |" for r in rows]
    return "\n".join([head, *body]) + "\n"


KINDS = ("steady", "step", "shs")


def write_lab(kind: str, scene: Scene, out_dir, overwrite=False, **kw) -> list[Path]:
    """Run one protocol (``steady``, ``step`` or ``shs``) and write its table (.md) and
    plot (.png) into ``out_dir``; returns the paths. Existing results there are replaced
    only with ``overwrite``; the protocol's run file (velocity_step.h5,
    slide_hold_slide.h5) is reused or resumed if it is the same run (``_run``)."""
    from .output import check_result_folder

    out = Path(out_dir)
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r}: allowed 'steady', 'step', 'shs'")
    check_result_folder(out, (f"{kind}.md", f"{kind}.png"), overwrite)
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _write_lab(kind, scene, out, overwrite=overwrite, **kw)
    except BaseException:
        if made and not any(out.iterdir()):  # bad input: leave nothing behind
            out.rmdir()
        raise


def _write_lab(kind, scene, out, overwrite, **kw):
    from .plots import plot_lab

    if kind == "steady":
        res = steady_curve(scene, kw["v"], kw.get("rho"))
        rows = [{"v": a, "chi": b, "mu": c, "amb": e} for a, b, c, e in
                zip(res["v"], res["chi"], res["mu"], res["a_minus_b"])]
        text = report(rows, {"v": "v [m/s]", "chi": "χ_ss", "mu": "μ_ss",
                             "amb": "a - b = dμ_ss/d ln v"})
    elif kind == "step":
        res = velocity_step(scene, kw["v1"], out / "velocity_step.h5", kw.get("t_step"),
                            overwrite=overwrite)
        text = report([res], {"v0": "v0 [m/s]", "v1": "v1 [m/s]", "stiffness": "k [Pa/m]",
                              "mu_ss0": "μ_ss0", "mu_peak": "μ peak", "mu_ss1": "μ_ss1",
                              "direct_effect": "a", "a_minus_b": "a - b",
                              "evolution_distance": "d_c [m]", "settled": "settled"})
    else:  # "shs" (write_lab checked the kind)
        res = slide_hold_slide(scene, kw["holds"], out / "slide_hold_slide.h5",
                               kw.get("reshear"), overwrite=overwrite)
        noise = 100 * scene["solver.rtol"]  # a Δμ peak below it is the solver's, not a peak
        rows = [{**r, "delta_mu_peak": f"0 (< {noise:.0e})"} if abs(r["delta_mu_peak"]) < noise
                else r for r in res["rows"]]
        text = report(rows, {"hold": "hold [s]", "mu_before": "μ before",
                             "relaxation": "relaxation Δμ", "delta_chi_hold": "Δχ over the hold",
                             "delta_mu_peak": "Δμ peak on re-shear",
                             "reshear_long_enough": "μ back to μ before"})
        if rows != res["rows"]:
            text += (f"\nA Δμ peak below {noise:.0e} (100 × solver.rtol) is shown as 0: below "
                     "that it is the solver's noise, and there is no peak above μ before the "
                     "hold.\n")
        if not all(r["reshear_long_enough"] for r in res["rows"]):
            text += ("\nWhere μ does not climb back to μ before the hold within the re-shear, "
                     "there is no Δμ peak (nan): give a longer --reshear.\n")
    md = out / f"{kind}.md"
    md.write_text(f"# {kind} of scene `{scene.name}`\n\n{text}")
    return [md, plot_lab(kind, res, scene, out / f"{kind}.png")]
