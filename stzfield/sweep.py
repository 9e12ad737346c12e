"""Parameter sweeps: every case its own scene and HDF5 file, run through Dask.

``sweep(scene, {"effects.vibration.rho": [0, 5e-4, 1e-3]})`` runs the grid (Cartesian
product) of the varied keys, or with ``zip_values=True`` the listed combinations. Each
case is written as ``<out>/cases/<case>.toml`` (the keys it sets) and run into
``<out>/cases/<case>.h5``; then ``<out>/summary.csv`` and ``<out>/summary.h5`` get one
row per case: the varied values, status, error, ``skipped`` (the case file was complete
and reused), ``wall_time`` [s] (what this sweep spent on the case: 0 for a reused one, the
resumed part for a resumed one; the case file's ``solver_wall_time`` has the whole run's),
and the event metrics of ``diagnostics.event_summary`` (clock advance against the baseline
case).

Everything is checked before any case runs: the keys and every value of every case, no
two identical cases, the baseline, the number of workers and the scheduler. A case file
already on disk is reused only if it is complete and holds the same case (the same
scene, tables and stzfield version); an interrupted or killed one of the same case is
resumed from its checkpoint; a case file holding another run (another base scene or
stzfield version) is replaced only with ``overwrite=True`` (``--force``): refused before
any case runs otherwise; so is a summary.csv that lists a case this sweep does not have
(the summary of another sweep; a sweep that adds cases to a folder keeps the old ones).
A summary.csv or summary.h5 that is not a stzfield sweep's is never replaced, not even
with ``overwrite``.

Cases run on a Dask cluster: a local one (2 workers by default) or an existing one given
by its scheduler address. Each case is its own ``stzfield run`` process, in its own
session: a Ctrl-C or SIGTERM reaches the sweep, which asks every running case to stop
(SIGTERM: the case stores its checkpoint and marks its file interrupted) and waits for
them; a case process also stops when its worker dies. A per-case wall-time limit stops a
case the same way. A
failed case does not stop the others; ``SweepError`` lists them after the summary is
written.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
import re
import signal
import subprocess
import sys
import tomllib
import uuid
from pathlib import Path

import h5py
import numpy as np

from .errors import AccuracyError, OutputError, RunInterrupted, SceneError, SweepError
from .files import replace_file
from .lock import WriterLock
from .scene import Scene, parse_set, variant_name

METRICS = ("n_events", "first_event_time", "first_event_mu", "clock_advance", "slip_duration",
           "peak_slip_rate", "stress_drop_mu", "slip_distance", "creep_distance",
           "steady_sliding")
METRIC_UNITS = {"first_event_time": "s", "clock_advance": "s", "slip_duration": "s",
                "peak_slip_rate": "m/s", "slip_distance": "m", "creep_distance": "m"}
MAX_WORKERS = 256
KILL_GRACE = 60.0  # s after a case's wall-time limit before its process is killed


def parse_vary(spec: str) -> tuple[str, list]:
    """'section.key=v1,v2,...' → (key, [v1, v2, ...]) with TOML-parsed values; or
    'section.key=[v1, v2, ...]', one TOML array of the values, for keys whose values are
    lists themselves (``loading.points=[[[0.01, 1.0]], [[0.02, 1.0]]]``: two cases)."""
    if not isinstance(spec, str) or "=" not in spec:
        raise SceneError(f"--vary {spec!r}: expected section.key=v1,v2,...")
    key, values = spec.split("=", 1)
    if values.strip().startswith("["):
        try:
            parsed = tomllib.loads(f"x = {values.strip()}")["x"]
        except (tomllib.TOMLDecodeError, ValueError, RecursionError):
            raise SceneError(f"--vary {spec!r}: a value list in brackets must be one TOML "
                             "array of the values, e.g. [[[0.01, 1.0]], [[0.02, 1.0]]]") from None
    else:
        items = values.split(",")
        if any(not v.strip() for v in items[:-1]):  # (a trailing comma is harmless)
            raise SceneError(f"--vary {spec!r}: an empty value between commas")
        parsed = [parse_set(f"{key}={v}")[1] for v in items if v.strip()]
    if not key.strip() or not parsed:
        raise SceneError(f"--vary {spec!r}: expected section.key=v1,v2,... with at least one value")
    return key.strip(), parsed


def expand_cases(vary: dict, zip_values: bool = False) -> list[list[tuple[str, object]]]:
    """Override lists for the grid of ``vary`` (or its listed combinations)."""
    if not isinstance(vary, dict) or not vary:
        raise SceneError("a sweep needs at least one varied key (--vary section.key=v1,v2,...)")
    for key, values in vary.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise SceneError(f"--vary {key}: needs a non-empty list of values, got {values!r}")
    keys = list(vary)
    if zip_values:
        lengths = {len(v) for v in vary.values()}
        if len(lengths) > 1:
            raise SceneError(f"--zip needs equally long value lists, got {sorted(lengths)}")
        combos = list(zip(*vary.values()))
    else:
        combos = list(itertools.product(*vary.values()))
    return [list(zip(keys, combo)) for combo in combos]


def _case_scene_text(case: Scene) -> str:
    """The keys a case sets, as TOML (the case file's scene; output.path is the sweep's)."""
    probe = Scene(case)
    probe.given = tuple((k, v) for k, v in (*case.given, *case.overrides) if k != "output.path")
    probe.preset_set = case.preset_set
    return probe.to_toml(only_given=True)


def plan_cases(scene: Scene, vary: dict, out: Path, zip_values=False) -> list[dict]:
    """Validated cases: name, overrides, scene, path. SceneError before any computation
    for an invalid value, two identical cases or colliding names."""
    from .runner import prepare

    if "output.path" in vary:
        raise SceneError("--vary output.path: a sweep names its case files itself "
                         "(OUT/cases/<case>.h5); choose the folder with -o")
    rows, seen, names = [], {}, set()
    for overrides in expand_cases(vary, zip_values):
        name = variant_name(scene.name, overrides)
        label = ", ".join(f"{k} = {v!r}" for k, v in overrides)
        try:
            case = scene.derive(overrides, name=name)
            prepare(case)  # tables, the initial profile on the grid, the size
        except SceneError as err:
            raise SceneError(f"sweep case {label}: {err}") from None
        key = tuple(sorted((k, repr(v)) for k, v in case.items() if k != "output.path"))
        if key in seen:
            raise SceneError(f"sweep cases {seen[key]} and {label} are the same case "
                             "(a value is listed twice); list each value once")
        if name in names:
            raise SceneError(f"sweep case {label}: its file name {name!r} collides with another "
                             "case's; use values that differ in their text")
        seen[key], names = label, names | {name}
        rows.append({"case": name, "overrides": overrides, "scene": case,
                     "path": out / "cases" / f"{name}.h5", **dict(overrides)})
    return rows


def _baseline(baseline, rows, keys):
    if baseline is None:
        return {"effects.vibration.rho": 0.0} if "effects.vibration.rho" in keys else None
    if not isinstance(baseline, dict) or not baseline:
        raise SceneError(f"--baseline {baseline!r}: expected section.key=value")
    for key, value in baseline.items():
        if key not in keys:
            raise SceneError(f"--baseline {key}={value!r}: not a varied key; varied: "
                             + ", ".join(keys))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(f"--baseline {key}={value!r}: must be a number")
    if not any(all(_same(r.get(k), v) for k, v in baseline.items()) for r in rows):
        raise SceneError("--baseline " + ", ".join(f"{k}={v!r}" for k, v in baseline.items())
                         + ": no case has these values")
    return baseline


def _same(a, b):
    try:
        return math.isclose(float(a), float(b), rel_tol=0, abs_tol=0)
    except (TypeError, ValueError):
        return False


def run_case(argv: list[str], path: str, stop_event: str | None = None,
             wall_limit: float | None = None) -> dict:
    """Run one case as its own process (on a Dask worker); never raises.

    The process starts in a new session (a terminal's Ctrl-C reaches only the sweep) and
    stops with SIGTERM when its worker dies. It is sent SIGTERM (a clean, resumable stop)
    when the Dask event ``stop_event`` is set, and SIGKILL if it outlives its wall-time
    limit by KILL_GRACE.
    """
    import time

    env = dict(os.environ, STZFIELD_PARENT_PID=str(os.getpid()))
    env.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "stzfield", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env=env, start_new_session=True)
    event = None
    if stop_event:
        try:
            from dask.distributed import Event

            event = Event(stop_event)
        except (ImportError, ValueError, OSError):
            event = None
    killed = False
    last_check = 0.0
    while True:
        try:
            proc.wait(timeout=0.2)
            break
        except subprocess.TimeoutExpired:
            pass
        now = time.perf_counter() - t0
        if wall_limit and now > wall_limit + KILL_GRACE and not killed:
            proc.kill()
            killed = True
        if event is not None and now - last_check > 1.0:
            last_check = now
            try:
                if event.is_set():
                    proc.send_signal(signal.SIGTERM)
            except Exception:  # noqa: BLE001  the scheduler is going away; the worker's death stops the case
                event = None
    err = proc.stderr.read().decode(errors="replace").strip().splitlines()
    proc.stderr.close()
    return {"returncode": proc.returncode, "error": err[-1] if err else "",
            "wall_time": time.perf_counter() - t0}


def dask_client(scheduler, n_workers, processes=False):
    """(client, local cluster or None): on the scheduler at that address, or on a local
    cluster of ``n_workers`` workers, threads of this process unless ``processes``."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as err:
            raise SceneError(f"--scheduler {scheduler!r}: cannot reach a Dask scheduler there "
                             f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    # Each case is its own process; the local workers only start and watch them, so they
    # are threads of this process: a Ctrl-C reaches the sweep alone, which stops the cases.
    # distributed's own log goes to stderr; at shutdown after a Ctrl-C a worker's heartbeat
    # can fail and log a traceback there. Its errors in this in-process cluster are not the
    # user's: the cases' outcomes are reported by the sweep itself.
    import logging

    # After a Ctrl-C, asyncio reports the cluster's cancelled tasks as never retrieved: of
    # worker processes (``fit``: the kernels hold the GIL, so threads would not run in
    # parallel), and now and then a comm of thread workers that timed out at shutdown.
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    # No dashboard; the scheduler's HTTP server (health and metrics routes) still starts,
    # on 8787 unless told otherwise, and warns on stderr when another cluster holds that
    # port (a second sweep at the same time): any free port of this host instead.
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=processes,
                           dashboard_address=None, silence_logs=logging.CRITICAL,
                           scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    return Client(cluster), cluster


def _check_resources(n_workers, scheduler, case_wall_time):
    if isinstance(n_workers, bool) or not isinstance(n_workers, int) or not 1 <= n_workers <= MAX_WORKERS:
        raise SceneError(f"--workers {n_workers!r}: must be an integer from 1 to {MAX_WORKERS}")
    if scheduler is not None and (not isinstance(scheduler, str) or not re.fullmatch(
            r"((tcp|tls|ucx|ws|wss|inproc)://)?[\w.\-\[\]:]+:\d+/?", scheduler)):
        raise SceneError(f"--scheduler {scheduler!r}: expected a Dask scheduler address such as "
                         "tcp://host:8786")
    if case_wall_time is not None and not (isinstance(case_wall_time, (int, float))
                                           and not isinstance(case_wall_time, bool)
                                           and 0 < case_wall_time < math.inf):
        raise SceneError(f"--case-wall-time {case_wall_time!r}: must be a number of seconds > 0")


def sweep(scene: Scene, vary: dict, out_dir: str | Path | None = None, *, zip_values=False,
          scheduler: str | None = None, n_workers: int = 2, baseline: dict | None = None,
          progress: bool = True, case_wall_time: float | None = None,
          allow_failures: bool = False, overwrite: bool = False) -> Path:
    """Run every case of ``vary`` through Dask; returns the path of summary.csv.

    ``baseline`` (key → value) picks the case that clock advance is measured against;
    by default the case with effects.vibration.rho = 0 if there is one.
    ``case_wall_time`` [s] stops a case (resumably) after that much wall time. Raises
    SceneError before any computation for bad input, SweepError after writing the
    summary if a case did not complete, AccuracyError after writing it if a complete case
    did not meet its accuracy.target (neither with ``allow_failures``), RunInterrupted if
    the sweep was interrupted (every case file then says how far it got). A case file of
    the same case is reused (complete) or resumed (interrupted, failed, killed); one that
    holds another run (another base scene, another stzfield version) is replaced only
    with ``overwrite``, else OutputError before any computation.
    """
    out = Path(out_dir or Path("output") / f"sweep_{scene.name}")
    _check_resources(n_workers, scheduler, case_wall_time)
    rows = plan_cases(scene, vary, out, zip_values)
    keys = list(vary)
    baseline = _baseline(baseline, rows, keys)
    for summary in (out / "summary.csv", out / "summary.h5"):  # not ours: never replaced
        if os.path.lexists(summary) and not _summary_cases(summary):  # a sweep has a case
            raise OutputError(f"'{summary}' is not the summary of a stzfield sweep (even "
                              "--force replaces only those); move it away or choose another "
                              "folder")
    if not overwrite:
        _check_replacements(rows, out)
    # an existing scheduler must be reachable before any file is made; a local cluster
    # is started only if a case needs to run
    remote = dask_client(scheduler, n_workers)[0] if scheduler else None
    try:
        try:
            (out / "cases").mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"cannot create the sweep folder '{out}': {err.strerror}") from None
        with WriterLock(out / "summary.csv"):
            interrupted = _run_all(rows, remote, n_workers, progress, case_wall_time)
            _add_metrics(rows, baseline)
            _write_summary(out, rows, keys)
    finally:
        if remote is not None:
            remote.close()
    summary = out / "summary.csv"
    if interrupted:
        raise RunInterrupted(f"sweep interrupted by {signal.Signals(interrupted).name}; every "
                             f"case file says how far it got; the summary is {summary}; run the "
                             "same sweep again to resume it", interrupted)
    failed = [r for r in rows if r["status"] != "complete"]
    unmet = [r["case"] for r in rows if r.get("_unmet")]
    if failed and not allow_failures:
        raise SweepError(f"{len(failed)} of {len(rows)} cases did not complete (summary: "
                         f"{summary}): " + "; ".join(f"{r['case']}: {r['status']}: {r['error']}"
                                                     for r in failed)
                         + (f"; complete but above their accuracy.target: {', '.join(unmet)}"
                            if unmet else ""), summary)
    if unmet and not allow_failures:
        raise AccuracyError(f"{len(unmet)} of {len(rows)} cases are complete but do not meet "
                            f"their accuracy.target (summary: {summary}; their error columns say "
                            f"by how much): " + ", ".join(unmet), summary)
    return summary


def _check_replacements(rows, out):
    """OutputError if a case file holds another run that the sweep would replace."""
    from .runner import existing_run

    other = []
    for row in rows:
        action, reason = existing_run(row["path"], row["scene"])
        if action == "force":
            other.append(f"{row['path'].name} ({reason})")
        toml = row["path"].with_suffix(".toml")  # written unless the case is reused
        if (action not in ("reuse", "fail") and os.path.lexists(toml)
                and not _holds(toml, _case_scene_text(row["scene"]))):
            other.append(f"{toml.name} (not this case's scene)")
    if other:
        raise OutputError(f"{len(other)} file(s) in '{out / 'cases'}' are not this sweep's, "
                          f"e.g. {other[0]}; pass --force (overwrite=True) to replace them, or "
                          "choose another folder")
    # the CSV is the one that counts where both are there
    summary = next((s for s in (out / "summary.csv", out / "summary.h5") if s.exists()), None)
    if summary is None:
        return
    dropped = _summary_cases(summary) - {row["case"] for row in rows}
    if dropped:
        what = f"cases this sweep does not have, e.g. {sorted(dropped)[0]}"
        raise OutputError(f"'{summary}' is the summary of another sweep ({what}); pass "
                          "--force (overwrite=True) to replace it, or choose another folder")


def _holds(path, text) -> bool:
    """Whether ``path`` is a plain file (not a link) with the TOML content of ``text``."""
    try:
        return (not os.path.islink(path)
                and tomllib.loads(Path(path).read_text(encoding="utf-8")) == tomllib.loads(text))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False


def _summary_cases(summary) -> set[str] | None:
    """The case names a summary.csv or summary.h5 lists; None if it is not one."""
    try:
        if summary.suffix == ".csv":
            return {r["case"] for r in read_summary(summary)}
        with h5py.File(summary, "r") as f:
            return {c.decode() if isinstance(c, bytes) else str(c) for c in f["case"][()]}
    except Exception:  # noqa: BLE001  whatever it is, it is not this sweep's summary
        return None


def _run_all(rows, remote, n_workers, progress, case_wall_time) -> int | None:
    """Run the cases that need it; fills status, error, skipped, wall_time per row.
    Returns the signal number if the sweep was interrupted."""
    from .output import file_info
    from .runner import existing_run

    jobs = []
    for row in rows:
        action, reason = existing_run(row["path"], row["scene"])
        row.update(skipped=action == "reuse", wall_time=0.0, action=action)
        if action == "fail":
            row.update(status="failed", error=reason if "another stzfield process" in reason
                       else f"{reason}; remove the file to recompute the case")
            continue
        if action == "reuse":
            continue
        toml_path = row["path"].with_suffix(".toml")
        text = _case_scene_text(row["scene"])
        replace_file(toml_path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        if action == "estimate":  # complete, its accuracy stage unfinished: go on with it
            argv = ["estimate", "--quiet", str(row["path"])]
        else:
            argv = ["run", "--quiet"] + (["--resume", str(row["path"])] if action == "resume"
                                         else [str(toml_path), "-o", str(row["path"])]
                                         + (["--force"] if action == "force" else []))
        if case_wall_time:
            argv += ["--wall-limit", repr(float(case_wall_time))]
        jobs.append((row, argv))
    signum = None
    if jobs:
        client, cluster = (remote, None) if remote is not None else dask_client(None, n_workers)
        try:
            signum = _submit(jobs, client, progress, case_wall_time)
        finally:
            if cluster is not None:
                client.close()
                cluster.close()
    for row in rows:  # a reused case is read too: its file may say its target is not met
        if row.get("status") == "failed":
            continue
        try:
            info = file_info(row["path"]) if row["path"].exists() else None
        except OutputError as err:
            info, row["error"] = None, str(err)
        if info is None and signum is not None:
            row["status"] = "interrupted"
            row["error"] = "the sweep was interrupted before this case started"
        elif info is None:
            row["status"] = "failed"
            row["error"] = row.get("error") or "no output file was written"
        else:
            row["status"] = info["status"]
            if info["status"] != "complete":
                row["error"] = info["error"] or row.get("error", "")
            elif info["attrs"].get("accuracy_state") == "interrupted":
                row["status"] = "interrupted"  # the run is complete, its error estimate is not
                row["error"] = ("its error estimate or refinement towards accuracy.target was "
                                "interrupted")
            elif info["attrs"].get("accuracy_state") == "unmet":
                row["error"] = "complete, but its accuracy.target is not met"
                row["_unmet"] = True
            else:
                row["error"] = ""
    return signum


def _submit(jobs, client, progress, case_wall_time) -> int | None:
    """Run the jobs on Dask; on SIGINT/SIGTERM ask every case to stop and wait for them."""
    import threading

    from dask.distributed import Event, as_completed, wait
    from tqdm import tqdm

    got = {}
    old = None
    if threading.current_thread() is threading.main_thread():
        def on_term(sig, frame):
            got["sig"] = sig
            raise KeyboardInterrupt
        old = signal.signal(signal.SIGTERM, on_term)
    stop = None
    futures: dict = {}
    try:
        stop_name = f"stzfield-stop-{uuid.uuid4().hex}"
        stop = Event(stop_name, client=client)
        futures = {client.submit(run_case, argv, str(row["path"]), stop_name, case_wall_time,
                                 pure=False): row for row, argv in jobs}
        with tqdm(total=len(futures), desc="sweep", unit="case", disable=not progress) as bar:
            for fut in as_completed(futures):
                try:
                    futures[fut].update(fut.result())
                except Exception as err:  # noqa: BLE001  a lost worker fails its case, not the sweep
                    futures[fut]["error"] = f"{type(err).__name__}: {err}"
                bar.update()
        return None
    except KeyboardInterrupt:
        if stop is not None and futures:
            try:
                stop.set()
                wait(list(futures), timeout=KILL_GRACE)
            except (KeyboardInterrupt, Exception):  # noqa: BLE001  a second interrupt: the cases' own handlers still stop them
                pass
        return got.get("sig", signal.SIGINT)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _add_metrics(rows, baseline):
    from .diagnostics import event_summary, slip_events
    from .output import read_output

    data = {}
    for row in rows:
        if row["status"] == "complete":
            try:
                data[row["case"]] = read_output(row["path"])
            except OutputError as err:
                row.update(status="failed", error=f"OutputError: {err}")
    base_events = None
    if baseline:
        for row in rows:
            if row["case"] in data and all(_same(row.get(k), v) for k, v in baseline.items()):
                base_events = slip_events(data[row["case"]])
                break
    from .accuracy import metric_errors, read_estimate

    for row in rows:
        if row["case"] not in data or row["status"] != "complete":
            row.update({m: math.nan for m in METRICS})
            continue
        d = data.pop(row["case"])
        ev = slip_events(d, baseline=base_events)
        row.update(event_summary(ev))
        est = read_estimate(d)
        if est is not None:
            row.update(metric_errors(est, ev))


def _write_summary(out, rows, keys):
    errors = [f"{m}_error" for m in METRICS if any(f"{m}_error" in r for r in rows)]
    for row in rows:
        for c in errors:
            row.setdefault(c, math.nan)
    cols = ["case", *keys, "status", "error", "skipped", "wall_time", *METRICS, *errors, "path"]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for row in rows:
            w.writerow({**row, "path": str(row["path"])})
    with h5py.File(out / "summary.h5", "w") as f:
        for c in cols:
            values = [str(row.get(c)) if c == "path" else row.get(c) for row in rows]
            if all(isinstance(v, (bool, np.bool_)) for v in values):
                f[c] = np.array(values, dtype=bool)
            elif all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                     for v in values):
                f[c] = np.array(values, dtype=float)
            else:
                f[c] = np.array([str(v) for v in values], dtype=h5py.string_dtype())
            if c in METRIC_UNITS:
                f[c].attrs["units"] = METRIC_UNITS[c]


def format_summary(path, keys) -> str:
    """The summary as a fixed-width table: the varied keys, status and the main metrics
    (with their estimated errors where the cases have them)."""
    rows = read_summary(path)
    cols = [*keys, "status", "n_events", "first_event_time", "clock_advance", "peak_slip_rate",
            "slip_duration"]
    cols += [c for c in ("first_event_time_error", "peak_slip_rate_error") if rows and c in rows[0]]
    units = {**METRIC_UNITS, "first_event_time_error": "s", "peak_slip_rate_error": "m/s"}

    def cell(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    head = [f"{c} [{units[c]}]" if c in units else c for c in cols]
    table = [head] + [[cell(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    return "\n".join("  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in table)


def read_summary(path, as_pandas: bool = False):
    """Rows of a summary.csv with numbers converted; ``as_pandas=True``: a
    ``pandas.DataFrame`` whose ``attrs["units"]`` gives each column's unit."""
    if as_pandas:
        import pandas as pd

        df = pd.read_csv(path)
        df.attrs["units"] = {c: METRIC_UNITS.get(c.removesuffix("_error"), "1") for c in df.columns
                             if c.removesuffix("_error") in METRICS}
        return df
    def conv(v):
        for cast in (int, float):
            try:
                return cast(v)
            except ValueError:
                pass
        return {"True": True, "False": False}.get(v, v)

    with open(path) as f:
        return [{k: conv(v) for k, v in row.items()} for row in csv.DictReader(f)]
