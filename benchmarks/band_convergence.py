"""Grid convergence of shear bands through three slip events: uniform against refined grids.

    python benchmarks/band_convergence.py [--scenes shear_band_seeded,shear_band_h1mm,shear_band_thin]
        [--rtol 1e-8] [--workers 2] [--out docs/bench/band_convergence.md]
        [--set KEY=VALUE ...] [--runs output/bench/band_convergence] [--report-only]

For each band scene, runs a ladder of uniform grids and a ladder of refined grids
(grid.spacing = "refined", the scene's window and factor, or ``WINDOWS``) at a tight tolerance (the time
error is far below the space error: checked by one run at rtol/10 on the finest grid) and
compares, for events 1 to 3, the time of the stress peak, the peak slip rate and the band
width at that peak against the finest refined run. Observed orders come from three
consecutive grids of one ladder, p = log2(|Q_N - Q_2N| / |Q_2N - Q_4N|). Prints a
markdown table, writes it to --out with an error-against-cost plot beside it. ``--set``
changes a scene key in every run (e.g. ``effects.diffusion.D0=1e-6``); give such a study its
own --runs and --out. A run of some scenes replaces their rows in --runs/results.json and
keeps the other scenes' (each row names the version it was run on), so the table always
covers every scene run into that folder; ``--report-only`` rewrites the table and plot from it.
"""

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import stzfield
from stzfield.diagnostics import slip_events

ROOT = Path(__file__).resolve().parents[1]
LADDERS = {  # scene: (uniform N, refined N) — the refined window is the scene's own
    "shear_band_seeded": ((128, 256, 512, 1024, 2048), (128, 256, 512, 1024, 2048)),
    "shear_band_h1mm": ((64, 128, 256, 512, 1024), (32, 64, 128, 256, 512)),
    "shear_band_thin": ((256, 512, 1024, 2048, 4096), (64, 128, 256, 512, 1024, 2048)),
}
EVENTS = 3
LADDER_KEYS = ("grid.n", "grid.spacing", "solver.rtol", "solver.atol")
WINDOWS = {  # for scenes shipped on a uniform grid: the band's whole path with a margin
    "shear_band_seeded": {"refine_from": 2.6e-3, "refine_to": 7.4e-3, "refine_factor": 8.0,
                          "refine_ramp": 4e-4}}


def band_scene(scene_name, spacing, n, rtol, overrides=()):
    """The shipped scene, with ``overrides`` ("KEY=VALUE"), on N cells of the given spacing
    (its refined window kept, or dropped for a uniform or moving grid) at rtol (atol =
    rtol/1000)."""
    given = stzfield.load_scene(scene_name, list(overrides)).to_dict(only_given=True)
    grid = given.setdefault("grid", {})
    if spacing in ("uniform", "moving"):
        for key in [k for k in grid if k.startswith("refine_")]:
            del grid[key]
    elif "refine_from" not in grid:
        grid.update(WINDOWS[scene_name])
    grid.update(n=n, spacing=spacing)
    given.setdefault("solver", {}).update(rtol=rtol, atol=rtol * 1e-3)
    return stzfield.make_scene(given, name=f"{scene_name}__{spacing}_{n}_{rtol:g}")


def event_peaks(d, ev):
    """For each of the first EVENTS events of a run's data d (``slip_events`` ev): the sample
    time at its μ peak, the largest stored slip rate between its μ peak and trough and the
    band width at that sample."""
    t, rate, rows = d["t"], d["slip_rate"], []
    for k in range(min(EVENTS, ev["n_events"])):
        a, b = np.searchsorted(t, [ev["peak_times"][k], ev["min_times"][k]])
        j = a + int(np.argmax(rate[a:b + 1]))
        rows.append({"time": float(t[a]), "peak_slip_rate": float(rate[j]),
                     "band_width": float(d["band_width"][j])})
    return rows


def _run(job):
    scene_name, spacing, n, rtol, folder, overrides = job
    scene = band_scene(scene_name, spacing, n, rtol, overrides)
    path = Path(folder) / f"{scene.name}.h5"
    t0 = time.perf_counter()
    d = stzfield.read_output(stzfield.run(scene, path, progress=False, overwrite=True))
    wall = time.perf_counter() - t0
    rows = event_peaks(d, slip_events(d))
    dz = d["dz"]
    return {"scene": scene_name, "spacing": spacing, "n": n, "rtol": rtol, "wall": wall,
            "version": stzfield.__version__, "overrides": list(overrides),
            "solver_wall": float(d["attrs"]["solver_wall_time"]),
            "steps": int(d["attrs"]["solver_steps"]), "rejected": int(d["attrs"]["solver_rejected"]),
            "dz_min": float(dz.min()),
            "grading": float(np.max(np.maximum(dz[1:] / dz[:-1], dz[:-1] / dz[1:]))),
            "events": rows}


QUANTITIES = (("time", "Δt [s]", False), ("peak_slip_rate", "peak v", True),
              ("band_width", "width", True))


def reference(runs):
    """The finest refined run of one scene's runs: what the others are compared with."""
    return max((r for r in runs if r["spacing"] == "refined"), key=lambda r: r["n"])


def _error(r, ref, k, q, rel):
    if k >= len(r["events"]) or k >= len(ref["events"]):
        return math.inf
    e = abs(r["events"][k][q] - ref["events"][k][q])
    return e / abs(ref["events"][k][q]) if rel else e


def _orders(ladder, k, q):
    out = []
    for a, b, c in zip(ladder, ladder[1:], ladder[2:]):
        try:
            d1 = abs(a["events"][k][q] - b["events"][k][q])
            d2 = abs(b["events"][k][q] - c["events"][k][q])
            out.append(math.log2(d1 / d2) if d1 > 0 and d2 > 0 else math.nan)
        except IndexError:
            out.append(math.nan)
    return out


def table(results, check):
    lines = []
    by_scene = {}
    for r in results:
        by_scene.setdefault(r["scene"], []).append(r)
    for scene, runs in by_scene.items():
        ref = reference(runs)
        versions = ", ".join(sorted({r.get("version", "?") for r in runs}))
        lines += [f"### {scene}", "",
                  f"Run on stzfield {versions}. Reference: refined N = {ref['n']} (smallest cell {ref['dz_min'] * 1e6:.3g} µm), "
                  f"rtol {ref['rtol']:g}. Errors against it; relative for slip rate and width.", ""]
        if scene in check:
            c = check[scene]
            dt = max(_error(c, ref, k, "time", False) for k in range(EVENTS))
            lines += [f"Time-integration error of the reference (its rerun at rtol "
                      f"{c['rtol']:g}): event times within {dt:.2g} s.", ""]
        head = "| grid | N | smallest cell [µm] | max neighbour ratio | wall [s] | steps | rejected |"
        for k in range(EVENTS):
            head += f" event {k + 1}: Δt [s] | peak v | width |"
        lines += [head, "|" + "---|" * (7 + 3 * EVENTS)]
        for r in sorted(runs, key=lambda r: (r["spacing"], r["n"])):
            if r is ref:
                continue
            row = (f"| {r['spacing']} | {r['n']} | {r['dz_min'] * 1e6:.3g} | {r['grading']:.3f} | "
                   f"{r['solver_wall']:.2f} | {r['steps']} | {r['rejected']} |")
            for k in range(EVENTS):
                row += "".join(f" {_error(r, ref, k, q, rel):.2g} |" for q, _, rel in QUANTITIES)
            lines.append(row)
        lines += ["", "Observed orders p = log2(|Q_N − Q_2N| / |Q_2N − Q_4N|), by the middle N "
                  "of each triple:", "", "| grid | N | " + " | ".join(
                      f"event {k + 1} {name}" for k in range(EVENTS) for _, name, _ in QUANTITIES)
                  + " |", "|" + "---|" * (2 + 3 * EVENTS)]
        for spacing in ("uniform", "refined"):
            ladder = sorted((r for r in runs if r["spacing"] == spacing), key=lambda r: r["n"])
            cols = [_orders(ladder, k, q) for k in range(EVENTS) for q, _, _ in QUANTITIES]
            for i, mid in enumerate(ladder[1:-1]):
                lines.append(f"| {spacing} | {mid['n']} | " + " | ".join(
                    f"{c[i]:.2f}" for c in cols) + " |")
        lines.append("")
    return "\n".join(lines)


def same_cell_table(results):
    """Each refined run (but the reference) beside the uniform run with the same smallest
    cell (within 10 %): walls, the largest event-time error of events 1-3, and the ratio
    of the walls."""
    lines = ["| scene | refined N | smallest cell [µm] | wall [s] | max event-time error, "
             "events 1–3 [s] | uniform N, same cell | wall [s] | its error [s] | "
             "uniform / refined wall |", "|---|---|---|---|---|---|---|---|---|"]
    for scene in dict.fromkeys(r["scene"] for r in results):
        runs = [r for r in results if r["scene"] == scene]
        ref = reference(runs)

        def err(x):
            return ("(reference)" if x is ref else
                    f"{max(_error(x, ref, k, 'time', False) for k in range(EVENTS)):.2g}")
        for r in sorted((r for r in runs if r["spacing"] == "refined"), key=lambda r: r["n"]):
            same = [u for u in runs if u["spacing"] == "uniform"
                    and abs(u["dz_min"] / r["dz_min"] - 1) < 0.1]
            if not same:
                continue
            u = same[0]
            lines.append(f"| {scene} | {r['n']} | {r['dz_min'] * 1e6:.3g} | "
                         f"{r['solver_wall']:.2f} | {err(r)} | {u['n']} | {u['solver_wall']:.2f} | "
                         f"{err(u)} | {u['solver_wall'] / r['solver_wall']:.1f} |")
    return "\n".join(lines)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in results})
    fig, axs = plt.subplots(1, len(scenes), figsize=(4.5 * len(scenes), 3.8), squeeze=False)
    for ax, scene in zip(axs[0], scenes):
        runs = [r for r in results if r["scene"] == scene]
        ref = reference(runs)
        for spacing, marker in (("uniform", "o-"), ("refined", "s-")):
            ladder = sorted((r for r in runs if r["spacing"] == spacing and r is not ref),
                            key=lambda r: r["n"])
            err = [max(_error(r, ref, k, "time", False) for k in range(EVENTS)) for r in ladder]
            ax.loglog([r["solver_wall"] for r in ladder], err, marker, label=spacing)
            for r, e in zip(ladder, err):
                ax.annotate(str(r["n"]), (r["solver_wall"], e), fontsize=7)
        ax.set_title(scene, fontsize=9)
        ax.set_xlabel("solver wall time [s]")
        ax.set_ylabel("max |Δ event time|, events 1-3 [s]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=",".join(LADDERS))
    ap.add_argument("--rtol", type=float, default=1e-8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "docs" / "bench" / "band_convergence.md"))
    ap.add_argument("--runs", default=str(ROOT / "output" / "bench" / "band_convergence"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene key changed in every run")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite --out and its plot from --runs/results.json, run nothing "
                    "(--scenes and --rtol are then not used)")
    args = ap.parse_args()
    scenes = list(dict.fromkeys(args.scenes.split(",")))
    fixed = [kv for kv in args.set if (key := kv.split("=")[0].strip()) in LADDER_KEYS
             or key.startswith("grid.refine_")]
    if fixed:
        raise SystemExit(f"--set {fixed[0]}: the ladders set that key themselves; allowed: any "
                         f"other scene key (not {', '.join(LADDER_KEYS)}, grid.refine_*)")
    try:
        for scene in scenes:
            if scene not in LADDERS:
                raise SystemExit(f"--scenes: {scene!r} has no ladder; allowed: {', '.join(LADDERS)}")
            stzfield.load_scene(scene, args.set)
    except stzfield.errors.SceneError as err:
        raise SystemExit(str(err)) from None
    folder = Path(args.runs)
    store = folder / "results.json"
    kept, kept_check = [], {}
    if store.exists():
        try:
            old = json.loads(store.read_text())
            rows = old["results"] + list(old["check"].values())
            if any(r["scene"] not in LADDERS for r in rows):
                raise SystemExit(f"{store} holds runs of a scene that has no ladder now: "
                                 "give another --runs")
            if any(sorted(r.get("overrides", [])) != sorted(args.set) for r in rows):
                raise SystemExit(f"{store} holds runs with other --set values: give this "
                                 "study its own --runs")
            kept = [r for r in old["results"] if r["scene"] not in scenes]
            kept_check = {s: c for s, c in old["check"].items() if s not in scenes}
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise SystemExit(f"{store}: not a results file of this script ({err!r}); "
                             "move it away or give another --runs") from None
    if args.report_only:
        if not store.exists():
            raise SystemExit(f"--report-only: no {store}")
        kept, kept_check = old["results"], old["check"]
        scenes = []
    folder.mkdir(parents=True, exist_ok=True)
    jobs, checks = [], []
    for scene in scenes:
        uni, ref = LADDERS[scene]
        jobs += [(scene, "uniform", n, args.rtol, folder, args.set) for n in uni]
        jobs += [(scene, "refined", n, args.rtol, folder, args.set) for n in ref]
        checks.append((scene, "refined", ref[-1], args.rtol / 10, folder, args.set))
    jobs = checks + sorted(jobs, key=lambda j: -j[2])  # the longest first
    with ProcessPoolExecutor(max(1, args.workers)) as ex:
        done = list(ex.map(_run, jobs))
    check = kept_check | {r["scene"]: r for r in done[: len(checks)]}
    order = list(LADDERS)
    results = sorted(kept + done[len(checks):], key=lambda r: order.index(r["scene"]))
    text = (table(results, check) + "\n### Refined against uniform at the same smallest cell\n\n"
            + same_cell_table(results) + "\n")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    def given(flag, value, default):
        path = Path(value).resolve()
        if path == Path(default).resolve():
            return ""
        return f" {flag} {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}"

    command = ("python benchmarks/band_convergence.py" + "".join(f" --set {kv}" for kv in args.set)
               + given("--runs", args.runs, ap.get_default("runs"))
               + given("--out", args.out, ap.get_default("out")))
    header = ("# Shear-band grid convergence through three events\n\nGenerated by "
              f"`{command}` (rodas4; wall times on this machine, one or two runs at a time; "
              "`--scenes NAME` re-runs one scene's ladders and keeps the others').\n\n"
              f"![error against cost]({out.with_suffix('.png').name})\n\n")
    out.write_text(header + text)
    if not args.report_only:
        tmp = store.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"results": results, "check": check}, indent=1))
        tmp.replace(store)
    plot(results, out.with_suffix(".png"))
    print(text)


if __name__ == "__main__":
    main()
