"""Error estimates of a run, from companion runs: ``estimate(path)``.

What a user reads from a run (``measures``): for every slip event k, its time [s], peak μ,
stress drop, peak slip rate [m/s] and duration [s]; for a layer (N > 1) the band width and
centre [m] at each event's peak; μ(t) as a whole (max |Δμ| on a common time grid); the
final χ(z) (max relative difference of cell averages).

- Time error: the same scene at rtol/10, atol/10 (``TIGHTEN``). The tolerance-proportional
  error of the companion is about ten times smaller; e_t = 2 |Q(r) - Q(r/10)|
  (``SAFETY_TIME``: an upper bound, since the ratio of error to tolerance varies along a
  run by about that much).
- Space error (N > 1): the same scene at the tight tolerance on 2N cells. Richardson's
  estimate of the error of Q(N) from d = |Q(N) - Q(2N)| is e_s = d 2^p/(2^p - 1), with
  the order p = ``P_SPACE`` = 0.6: an upper bound for every order above 0.6 (a shear band
  after its first event converges at an order of 0.8 to 1, smooth solutions at 2 to 3,
  where this overestimates by up to 3 times). Coarser companions would be cheaper but fail exactly where the estimate
  matters: on N/2 or N/4 cells a band that N barely resolves is not resolved at all, and
  the estimate came out up to 1000 times too large.
- The estimate is e = e_t + e_s. Events are matched by their order; an event the
  companions do not have gets an infinite estimate (it is not resolved). A difference that
  happens to be small between the runs gives a small estimate: the validation (below)
  shows how often that happens (an event's duration, the difference of two times that
  shift together, is the quantity most exposed).

The estimates are validated against fine references on three kinds of scene in
``tests/test_accuracy.py``. ``refine(scene, target)`` reruns with a tighter tolerance
and/or a finer grid until every event measure is estimated within ``target`` (relative).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .diagnostics import event_stress, stress_events
from .errors import RunInterrupted, SolverError, signal_name
from .output import cell_edges, read_output

from .scene import COMPANION_TIGHTEN as TIGHTEN
SAFETY_TIME = 2.0  # e_t = 2 |Q(r) - Q(r/10)|: the companion keeps a tenth of the error, and the
                   # tolerance-to-error ratio varies along a run
P_SPACE = 0.6
EVENT_QUANTITIES = (("time", "s"), ("peak_mu", "1"), ("stress_drop", "1"),
                    ("peak_slip_rate", "m/s"), ("duration", "s"), ("end_time", "s"))
SERIES_GRID = 20001


def measures(d) -> dict[str, tuple[float, str]]:
    """{quantity: (value, unit)} of an output dict (``read_output``)."""
    t, mu, rate = d["t"], event_stress(d), d["slip_rate"]
    peaks, mins = stress_events(t, mu)
    out = {}
    for k, (a, b) in enumerate(zip(peaks, mins), start=1):
        values = (t[a], mu[a], mu[a] - mu[b], rate[a:b + 1].max(), t[b] - t[a], t[b])
        for (name, unit), value in zip(EVENT_QUANTITIES, values):
            out[f"event {k} {name}"] = (float(value), unit)
        if d["chi"].shape[1] > 1:
            out[f"event {k} band_width"] = (float(d["band_width"][a]), "m")
            out[f"event {k} band_center"] = (float(d["band_center"][a]), "m")
    return out


def _coarsen(chi, n, dz=None):
    """Cell averages of χ(z) on n cells (exact for a finite-volume field on N = m·n cells
    of a nested grid; ``dz``: the widths of the N cells, None if uniform)."""
    m = chi.size // n
    if m <= 1:
        return chi
    if dz is None:
        return chi[: m * n].reshape(n, m).mean(axis=1)
    w = np.asarray(dz)[: m * n].reshape(n, m)
    return (chi[: m * n].reshape(n, m) * w).sum(axis=1) / w.sum(axis=1)


def _remap(chi, src, dst):
    """The averages over the cells of edges ``dst`` of χ constant on the cells of edges
    ``src`` (exact: the integral ∫χ dz is linear within each source cell)."""
    F = np.r_[0.0, np.cumsum(chi * np.diff(src))]
    return np.diff(np.interp(dst, src, F)) / np.diff(dst)


def _differences(a, b):
    """{quantity: |Q_a - Q_b|} for every quantity of run a (inf where b lacks it), plus
    μ(t) and the final χ(z) compared on the coarser of the two."""
    ma, mb = measures(a), measures(b)
    out = {q: abs(v - mb[q][0]) if q in mb else math.inf for q, (v, _) in ma.items()}
    T = min(a["t"][-1], b["t"][-1])
    grid = np.linspace(0.0, T, SERIES_GRID)
    out["mu(t) max"] = float(np.max(np.abs(np.interp(grid, a["t"], a["mu"])
                                            - np.interp(grid, b["t"], b["mu"]))))
    n = min(a["chi"].shape[1], b["chi"].shape[1])
    if "z_edges" in a or "z_edges" in b:  # moving cells are not nested: remap onto the coarser
        ea, eb = cell_edges(a, [-1])[0], cell_edges(b, [-1])[0]
        onto = ea if a["chi"].shape[1] == n else eb
        ca, cb = _remap(a["chi"][-1], ea, onto), _remap(b["chi"][-1], eb, onto)
    else:
        ca, cb = _coarsen(a["chi"][-1], n, a.get("dz")), _coarsen(b["chi"][-1], n, b.get("dz"))
    out["final chi max rel"] = float(np.max(np.abs(ca - cb) / np.abs(cb)))
    return out


def _companion_scene(scene, rtol_factor=1.0, n_factor=1):
    from .scene import make_scene

    pairs = [("solver.rtol", scene["solver.rtol"] / rtol_factor),
             ("solver.atol", scene["solver.atol"] / rtol_factor),
             ("accuracy.estimate", False), ("accuracy.target", 0.0)]
    if n_factor != 1:
        pairs.append(("grid.n", int(round(scene["grid.n"] / n_factor))))
    return make_scene(scene.to_dict(), pairs, name=scene.name + "_companion", strict=False)


def _left(deadline):
    """Seconds until ``deadline`` (time.monotonic), None if there is none; RunInterrupted
    once it has passed."""
    import time

    if not math.isfinite(deadline):
        return None
    left = deadline - time.monotonic()
    if left <= 0:
        raise RunInterrupted("the wall-time limit was reached", None)
    return left


def _run(scene, folder, tag, deadline=math.inf, allow_large=False):
    from .runner import run

    return read_output(run(scene, Path(folder) / f"{tag}.h5", progress=False, accuracy=False,
                           wall_limit=_left(deadline), allow_large=allow_large))


def companions(scene):
    """The scenes of the companion runs of ``scene``'s error estimate."""
    return [_companion_scene(scene, TIGHTEN)] + (
        [_companion_scene(scene, TIGHTEN, n_factor=0.5)] if scene["grid.n"] > 1 else [])


def check_companions(scene, allow_large=False, who="the error estimate"):
    """SceneError (before any run) if a companion of ``scene`` would write more than 2 GB,
    unless ``allow_large``; the message names it as ``who``'s companion; returns them."""
    from .runner import check_size

    runs = companions(scene)
    for sc in runs:
        check_size(sc, allow_large, notice=False, label=f"{who}: its companion run at "
                   f"solver.rtol = {sc['solver.rtol']:g}, grid.n = {sc['grid.n']}")
    return runs


def estimate(path, write=True, wall_limit=None, allow_large=False) -> dict:
    """Error estimates of the complete run in ``path`` (its own scene) from companion runs;
    stored in the file's ``error_estimate`` attribute (JSON) unless ``write=False``.
    Holds the file's writer lock throughout (a run or estimate of the same file at the
    same time is refused); OutputError if the file is not complete or a table it read has
    changed; RunInterrupted (resumable: run it again) on a signal or after ``wall_limit``
    seconds; SceneError before any run if a companion would write more than 2 GB, unless
    ``allow_large``.

    Returns {"rows": [{quantity, unit, value, time_error, space_error, estimate,
    relative}], "companions": [...], "wall_time": s}.
    """
    import time

    from .errors import OutputError
    from .lock import WriterLock
    from .output import stored_scene
    from .runner import check_tables

    path = Path(path)
    deadline = time.monotonic() + wall_limit if wall_limit is not None else math.inf
    with WriterLock(path):
        main = read_output(path)
        if main["attrs"]["status"] != "complete":
            raise OutputError(f"'{path}': error estimates need a complete run (this one is "
                              f"{main['attrs']['status']})")
        scene = stored_scene(path, main["attrs"]["scene"])
        check_tables(path, main["attrs"], scene)
        result = _estimate(path, main, scene, deadline, allow_large)
        if write:
            import h5py

            with h5py.File(path, "r+") as f:
                f.attrs["error_estimate"] = json.dumps(result)
    return result


def _estimate(path, main, scene, deadline, allow_large=False):
    import shutil
    import time

    n = scene["grid.n"]
    t0 = time.perf_counter()
    runs = check_companions(scene, allow_large)
    # beside the file, under its lock: what a killed estimate left there is removed here
    folder = path.with_name(f".{path.name}.companions")
    shutil.rmtree(folder, ignore_errors=True)
    try:
        folder.mkdir()
        tight = _run(runs[0], folder, "tight", deadline, allow_large)
        fine = _run(runs[1], folder, "fine", deadline, allow_large) if n > 1 else None
    except RunInterrupted as err:
        raise RunInterrupted(f"'{path}' is complete; its error estimate was interrupted "
                             f"({signal_name(err.signum)}); continue with: stzfield estimate "
                             f"{path}", err.signum) from None
    except SolverError as err:
        raise SolverError(f"'{path}' is complete, but a companion run of its error estimate "
                          f"failed: {err}") from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    e_time = _differences(main, tight)
    d_space = _differences(tight, fine) if fine is not None else None
    factor = 2.0**P_SPACE / (2.0**P_SPACE - 1.0)
    rows = []
    values = measures(main)
    values["mu(t) max"] = (0.0, "1")
    values["final chi max rel"] = (0.0, "1")
    for q, (value, unit) in values.items():
        et = SAFETY_TIME * e_time.get(q, math.inf)
        es = factor * d_space.get(q, math.inf) if d_space is not None else 0.0
        est = et + es
        rows.append({"quantity": q, "unit": unit, "value": value, "time_error": et,
                     "space_error": es, "estimate": est,
                     "relative": est / abs(value) if value else None})
    return {"rows": rows, "wall_time": time.perf_counter() - t0,
            "companions": [f"rtol/{TIGHTEN:g}"] + ([f"N = {2 * n}, rtol/{TIGHTEN:g}"]
                                                   if fine is not None else [])}


TARGET_KINDS = ("time", "peak_mu", "stress_drop", "peak_slip_rate", "duration", "band_width")


def worst(result) -> dict:
    """The event measure with the largest relative error estimate (the one
    ``accuracy.target`` applies to): its row, or an empty dict without events."""
    rows = [r for r in result["rows"] if r["quantity"].startswith("event ")
            and r["quantity"].split(" ", 2)[2] in TARGET_KINDS and r["relative"] is not None]
    if not rows:
        return {}
    return max(rows, key=lambda r: r["relative"] if math.isfinite(r["estimate"]) else math.inf)


def after_run(path, scene=None, wall_limit=None, allow_large=False):
    """What ``run`` does after a complete run whose scene sets accuracy.estimate or
    accuracy.target (and ``stzfield estimate`` on a file of such a scene): estimate; while
    the worst event measure is above the target, rerun with rtol/10 (where the time error
    dominates) or 2N (where the space error does), at most accuracy.max_refinements times
    in all (a continued stage counts the refinements already made).

    The file's writer lock is held throughout. Each refinement runs into a hidden file
    beside ``path`` that replaces it only once it is complete and estimated, so an
    interrupted refinement leaves the last complete run and its estimate in place. The
    file's ``accuracy_history`` (JSON) lists the settings tried, and ``accuracy_state`` says
    "met", "unmet", "estimated" (no target) or, until the stage ends (also after a kill),
    "interrupted". ``scene`` defaults to the file's own. AccuracyError if the target is not
    met; RunInterrupted on a signal or after ``wall_limit`` seconds (continue with
    ``stzfield estimate``). A refinement whose runs would write more than 2 GB (unless
    ``allow_large``) is not made: the stage ends there, as at accuracy.max_refinements.
    """
    import os
    import signal
    import time

    import h5py

    from .errors import AccuracyError
    from .lock import WriterLock, real_path
    from .output import file_info, stored_scene
    from .runner import check_size, run
    from .scene import make_scene

    path = real_path(Path(path))  # a symlink: the file it names is refined, the link kept
    deadline = time.monotonic() + wall_limit if wall_limit is not None else math.inf

    with WriterLock(path):
        attrs = file_info(path)["attrs"]
        if scene is None:
            scene = stored_scene(path, attrs["scene"])
        name = attrs.get("scene_name") or scene.name
        target = scene["accuracy.target"]
        history = json.loads(attrs.get("accuracy_history") or "[]")[:-1]
        trial = path.with_name(f".{path.stem}.refining{path.suffix}")
        trial.unlink(missing_ok=True)  # under the lock: left by a killed refinement

        def entry(sc, result):
            w = worst(result) if result else {}
            return {"rtol": sc["solver.rtol"], "atol": sc["solver.atol"], "n": sc["grid.n"],
                    "worst": w.get("quantity"), "relative": w.get("relative")}

        def record(file, state, entries):
            with h5py.File(file, "r+") as f:
                f.attrs["accuracy_history"] = json.dumps(entries)
                f.attrs["accuracy_state"] = state

        result = None
        try:
            if target > 0:
                record(path, "interrupted", history + [entry(scene, None)])  # until it ends
            # (past the deadline estimate still clears what a killed one left, then stops)
            result = estimate(path, wall_limit=None if wall_limit is None else
                              deadline - time.monotonic(), allow_large=allow_large)
            for _ in range(max(0, scene["accuracy.max_refinements"] - len(history))
                           if target > 0 else 0):
                w = worst(result)
                if not w or w["relative"] <= target:
                    break
                space = w["space_error"] > w["time_error"]
                pairs = ([("grid.n", 2 * scene["grid.n"])] if space else
                         [("solver.rtol", scene["solver.rtol"] / TIGHTEN),
                          ("solver.atol", scene["solver.atol"] / TIGHTEN)])
                try:
                    finer = make_scene(scene.to_dict(), pairs, name=name, strict=False)
                    check_size(finer, allow_large, notice=False)
                    check_companions(finer, allow_large)
                except Exception:  # noqa: BLE001  no finer setting allowed: stop refining
                    break
                try:
                    run(finer, trial, progress=False, overwrite=True, accuracy=False,
                        wall_limit=_left(deadline), allow_large=allow_large)
                    trial_result = estimate(trial, wall_limit=_left(deadline),
                                            allow_large=allow_large)
                except BaseException:
                    trial.unlink(missing_ok=True)
                    raise
                history.append(entry(scene, result))
                record(trial, "interrupted", history + [entry(finer, trial_result)])
                os.replace(trial, path)
                scene, result = finer, trial_result
        except (RunInterrupted, KeyboardInterrupt) as err:
            if target > 0:
                record(path, "interrupted", history + [entry(scene, result)])
            signum = err.signum if isinstance(err, RunInterrupted) else signal.SIGINT
            raise RunInterrupted(f"'{path}' is complete; its error estimate"
                                 + (" or refinement towards accuracy.target" if target > 0 else "")
                                 + f" was interrupted ({signal_name(signum)}); continue with: "
                                 f"stzfield estimate {path}", signum) from None
        w = worst(result)
        met = not (target > 0 and w and not w["relative"] <= target)
        record(path, "estimated" if target <= 0 else "met" if met else "unmet",
               history + [entry(scene, result)])
    if not met:
        raise AccuracyError(
            f"'{path}' is complete, but its worst event measure ({w['quantity']}) is estimated "
            f"within {w['relative']:.2g} (relative), above accuracy.target = {target:g}, after "
            f"{len(history)} refinements (solver.rtol = {scene['solver.rtol']:g}, grid.n = "
            f"{scene['grid.n']}); raise accuracy.max_refinements or the target")
    return result


def metric_errors(result, events) -> dict:
    """Error estimates of the sweep summary's metrics (``diagnostics.event_summary`` of
    ``events``): the first large event's time and peak μ, and the means over the cycles
    after it (the mean of their estimates) of slip duration, peak slip rate, stress drop."""
    rows = {r["quantity"]: r["estimate"] for r in result["rows"]}
    out = {}
    peaks = list(np.asarray(events["peak_times"]))
    first = events["first_event_time"]
    if peaks and math.isfinite(first):
        k = peaks.index(first) + 1
        out["first_event_time_error"] = rows.get(f"event {k} time", math.nan)
        out["first_event_mu_error"] = rows.get(f"event {k} peak_mu", math.nan)
    later = range(2, len(peaks) + 1) if len(peaks) > 1 else range(1, len(peaks) + 1)
    for metric, kind in (("slip_duration", "duration"), ("peak_slip_rate", "peak_slip_rate"),
                         ("stress_drop_mu", "stress_drop")):
        values = [rows.get(f"event {j} {kind}", math.nan) for j in later]
        out[f"{metric}_error"] = float(np.mean(values)) if values else math.nan
    return out


def summary(result) -> str:
    """Per kind of measure, the largest estimated error over the events (absolute and
    relative), and μ(t) and the final χ(z): a few lines for a run's end."""
    kinds: dict = {}
    for r in result["rows"]:
        q = r["quantity"]
        kind = q.split(" ", 2)[2] if q.startswith("event ") else q
        if kind in ("end_time", "band_center"):
            continue
        e, rel = r["estimate"], r["relative"]
        k = kinds.setdefault(kind, [0.0, 0.0, r["unit"], 0])
        k[0], k[3] = max(k[0], e), k[3] + 1
        if rel is not None:
            k[1] = max(k[1], rel)
    lines = [f"estimated error (time + space, from {', '.join(result['companions'])}; "
             f"{result['wall_time']:.3g} s):"]
    for kind, (e, rel, unit, count) in kinds.items():
        rel_text = f", relative {rel:.2g}" if rel else ""
        what = f"{kind} of {count} events" if count > 1 or kind in TARGET_KINDS else kind
        lines.append(f"  {what:34s} <= {e:.3g} {unit}{rel_text}")
    return "\n".join(lines)


def read_estimate(d) -> dict | None:
    """The stored estimate of an output dict (``read_output``), or None."""
    text = d["attrs"].get("error_estimate")
    return json.loads(text) if text else None
