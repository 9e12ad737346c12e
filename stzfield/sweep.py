"""Parameter sweeps: every case its own scene and HDF5 file, run through Dask.

``sweep(scene, {"effects.vibration.rho": [0, 5e-4, 1e-3]})`` runs the grid (Cartesian
product) of the varied keys, or with ``zip=True`` the listed combinations, each case as
its own scene written to ``<out>/cases/<case>.h5``, then writes ``<out>/summary.csv`` and
``<out>/summary.h5``: one row per case with the varied values, status, error, and the
event metrics of ``diagnostics.event_summary`` (clock advance against the baseline case).

Cases run on a Dask cluster: a local one (2 worker processes by default) or an existing
cluster given by its scheduler address, so a sweep that outgrows one machine runs
unchanged on many. A failed case is recorded with its error and does not stop the others;
a case whose file is already complete is not run again.
"""

from __future__ import annotations

import csv
import itertools
import math
import re
import tomllib
from pathlib import Path

import h5py
import numpy as np

from .scene import Scene, SceneError, make_scene, parse_set

METRICS = ("n_events", "first_event_time", "first_event_mu", "clock_advance", "slip_duration",
           "peak_slip_rate", "stress_drop_mu", "slip_distance", "creep_distance",
           "steady_sliding")
METRIC_UNITS = {"first_event_time": "s", "clock_advance": "s", "slip_duration": "s",
                "peak_slip_rate": "m/s", "slip_distance": "m", "creep_distance": "m"}


def parse_vary(spec: str) -> tuple[str, list]:
    """'section.key=v1,v2,...' → (key, [v1, v2, ...]) with TOML-parsed values."""
    if "=" not in spec:
        raise SceneError(f"--vary {spec!r}: expected section.key=v1,v2,...")
    key, values = spec.split("=", 1)
    return key.strip(), [parse_set(f"{key}={v}")[1] for v in values.split(",") if v.strip()]


def expand_cases(vary: dict, zip_values: bool = False) -> list[list[tuple[str, object]]]:
    """Override lists for the grid of ``vary`` (or its listed combinations)."""
    keys = list(vary)
    if zip_values:
        lengths = {len(v) for v in vary.values()}
        if len(lengths) > 1:
            raise SceneError(f"--zip needs equally long value lists, got {sorted(lengths)}")
        combos = list(zip(*vary.values()))
    else:
        combos = list(itertools.product(*vary.values()))
    return [list(zip(keys, combo)) for combo in combos]


def case_name(base: str, overrides) -> str:
    parts = [f"{k.rsplit('.', 1)[-1]}={v}" for k, v in overrides]
    return re.sub(r"[^A-Za-z0-9_.=+-]", "_", "__".join([base, *parts]))


def run_case(scene_toml: str, name: str, path: str) -> dict:
    """Run one case (on a Dask worker); never raises: returns status and error."""
    import time

    from .output import read_output
    from .run import run

    t0 = time.perf_counter()
    try:
        if Path(path).exists():
            try:
                if read_output(path)["attrs"].get("status") == "complete":
                    return {"status": "complete", "error": "", "skipped": True, "wall_time": 0.0}
            except (OSError, KeyError):
                pass
        scene = make_scene(tomllib.loads(scene_toml), name=name)
        run(scene, path, progress=False)
        return {"status": "complete", "error": "", "skipped": False,
                "wall_time": time.perf_counter() - t0}
    except Exception as err:  # a failed case is recorded, the sweep goes on
        return {"status": "failed", "error": f"{type(err).__name__}: {err}", "skipped": False,
                "wall_time": time.perf_counter() - t0}


def _client(scheduler, n_workers):
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    return Client(cluster), cluster


def sweep(scene: Scene, vary: dict, out_dir: str | Path | None = None, *, zip_values=False,
          scheduler: str | None = None, n_workers: int = 2, baseline: dict | None = None,
          progress: bool = True) -> Path:
    """Run every case of ``vary`` through Dask; returns the path of summary.csv.

    ``baseline`` (key → value) picks the case that clock advance is measured against;
    by default the case with effects.vibration.rho = 0 if there is one.
    """
    from dask.distributed import as_completed
    from tqdm import tqdm

    out = Path(out_dir or Path("output") / f"sweep_{scene.name}")
    (out / "cases").mkdir(parents=True, exist_ok=True)
    cases = expand_cases(vary, zip_values)
    rows = []
    jobs = []
    for overrides in cases:
        name = case_name(scene.name, overrides)
        row = {"case": name, **{k: v for k, v in overrides}, "path": str(out / "cases" / f"{name}.h5")}
        try:
            case_scene = make_scene(scene.to_dict(), overrides, name=name)
            jobs.append((row, case_scene.to_toml()))
        except SceneError as err:
            row.update(status="failed", error=f"SceneError: {err}", skipped=False, wall_time=0.0)
        rows.append(row)
    client, cluster = _client(scheduler, n_workers)
    try:
        futures = {client.submit(run_case, toml_text, row["case"], row["path"], pure=False): row
                   for row, toml_text in jobs}
        bar = tqdm(total=len(futures), desc="sweep", unit="case", disable=not progress)
        for fut in as_completed(futures):
            futures[fut].update(fut.result())
            bar.update()
        bar.close()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    _add_metrics(rows, list(vary), baseline)
    _write_summary(out, rows, list(vary))
    return out / "summary.csv"


def _add_metrics(rows, keys, baseline):
    from .diagnostics import event_summary, slip_events
    from .output import read_output

    if baseline is None and "effects.vibration.rho" in keys:
        baseline = {"effects.vibration.rho": 0.0}
    base_events = None
    if baseline:
        for row in rows:
            if row["status"] == "complete" and all(
                    math.isclose(float(row.get(k, math.nan)), float(v), abs_tol=0)
                    for k, v in baseline.items()):
                base_events = slip_events(read_output(row["path"]))
                break
    for row in rows:
        if row["status"] != "complete":
            row.update({m: math.nan for m in METRICS})
            continue
        ev = slip_events(read_output(row["path"]), baseline=base_events)
        row.update(event_summary(ev))


def _write_summary(out, rows, keys):
    cols = ["case", *keys, "status", "error", "skipped", "wall_time", *METRICS, "path"]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow(row)
    with h5py.File(out / "summary.h5", "w") as f:
        for c in cols:
            values = [row.get(c) for row in rows]
            if all(isinstance(v, (bool, np.bool_)) for v in values):
                f[c] = np.array(values, dtype=bool)
            elif all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                     for v in values):
                f[c] = np.array(values, dtype=float)
            else:
                f[c] = np.array([str(v) for v in values], dtype=h5py.string_dtype())
            if c in METRIC_UNITS:
                f[c].attrs["units"] = METRIC_UNITS[c]


def read_summary(path) -> list[dict]:
    """Rows of a summary.csv with numbers converted."""
    def conv(v):
        for cast in (int, float):
            try:
                return cast(v)
            except ValueError:
                pass
        return {"True": True, "False": False}.get(v, v)

    with open(path) as f:
        return [{k: conv(v) for k, v in row.items()} for row in csv.DictReader(f)]
