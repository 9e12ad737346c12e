"""From a validated scene to a finished output file: ``run(scene)``.

Before any computation a run validates the scene (and its tables), estimates the size of
its output, checks the output path (never over an existing file unless asked, never over
a file that is not a stzfield output) and takes the file's writer lock. While it runs,
SIGINT and SIGTERM only raise a flag that is checked after every accepted step (rodas4's
compiled steps, ``stepper``: after each call of them, within about 20 ms): the run
then stores a checkpoint of the integrator's exact state, marks the file 'interrupted'
and raises ``RunInterrupted`` (a second Ctrl-C interrupts at once and falls back on the
checkpoint of the last flush, at most about a second old). ``run(resume=FILE)``
continues from the checkpoint; with rodas4 the resumed file equals the uninterrupted
one bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import (SWALLOWED, OutputError, RunInterrupted, SceneError, SolverError,
                     signal_name)
from .laws import pack_params
from .layer import C_P1, LayerModel
from .layout import Layout
from .loading import Loading, stiffness_h
from .h5safe import checked_path
from .output import (FORMAT, LARGE_BYTES, Checkpoint, OutputWriter, estimate_size, file_info,
                     stored_scene)
from .lock import WriterLock
from .terms import flags
from .terms import params as term_params
from .profiles import initial_chi
from .sampling import Sampler, critical_points
from . import stepper
from .stepper import Stepper, grow
from .scene import Scene, as_pairs, load_scene, variant_name
from .integrators.segmented import Segmented
from .vibration import Vibration

RUN_SIZE_LIMIT = LARGE_BYTES  # [bytes] a run stops (resumably) once its file passes this

RESUMABLE = ("solver.method", "solver.rtol", "solver.atol", "output.dt", "output.dmu",
             "output.dlog_rate", "output.profile_dt")
NOTICE_BYTES = 1e8
RESUMABLE_STATUS = ("interrupted", "failed", "killed")


def params_at(scene: Scene, p: float) -> np.ndarray:
    """The packed parameters P of the kernels at normal stress p [Pa] (τ depends on p)."""
    return np.r_[pack_params(scene.section("material"), p), term_params(scene)]


def stiffness_ratio(scene: Scene, p: float) -> float:
    """k h / p [-] of μ̇ = (k h/p)(v/h - ⟨γ̇pl⟩)."""
    return stiffness_h(scene) / p


def set_pressure(model, scene: Scene, load: Loading, t: float):
    """The normal stress of the segment that starts at t: p, τ(p) and kh/p, and on a ramp
    of p its slope (the kernels then follow p(t), ``layer.pressure_at``)."""
    t_ref, p0, p1 = load.p_segment(t)
    p = p0 + p1 * (t - t_ref) if p1 else p0
    if p != model.pressure(t) or p1 or model.C[C_P1]:
        model.set_pressure(params_at(scene, p), stiffness_ratio(scene, p))
    model.set_pressure_ramp(t_ref, p0, p1, stiffness_h(scene), scene["material.a"],
                            scene["material.rho_g"])


def build_model(scene: Scene, vibration: Vibration | None = None) -> LayerModel:
    """The discretised layer of a scene, its forcing set for t = 0; effects it does not
    enable are not evaluated (``terms.flags``)."""
    p = scene["loading.p"]
    vib = vibration or Vibration(scene)
    load = Loading(scene)
    model = LayerModel(
        params_at(scene, p),
        n=scene["grid.n"],
        h=scene["loading.h"],
        v=scene["loading.v"],
        G_p=stiffness_ratio(scene, p),
        effects=flags(scene),
        D0=scene["effects.diffusion.D0"],
        ell=scene["effects.diffusion.length"],
        profile=vib.rho_w * vib.profile,
        chi_tilde=vib.chi_tilde,
        layout=Layout.of(scene),
    )
    model.set_segment(*vib.segment(0.0))
    model.loading = load
    model.set_pressure_ramp(0.0, p, 0.0)
    set_pressure(model, scene, load, 0.0)
    model.set_loading(*load.segment(0.0), load.amplitude, load.omega)
    model.inv_chi_tilde_numpy = vib.inv_chi_tilde
    return model


def initial_vector(scene: Scene, model: LayerModel) -> np.ndarray:
    """y0 = [χ(z, 0), μ(0), slip 0]."""
    return model.layout.pack(initial_chi(scene), scene["initial.mu"])


def existing_run(path: Path, scene: Scene) -> tuple[str, str]:
    """What to do with the file at ``path`` for a run of ``scene``: ('reuse' | 'resume' |
    'estimate' | 'run' | 'force' | 'fail', reason). Reuse a complete file of the same
    scene, tables and version ('estimate': its accuracy stage is to be finished,
    ``accuracy.after_run``); resume an interrupted, failed or killed one; 'force' replaces
    anything else (``sweep`` cases, ``lab`` runs)."""
    if not path.exists():
        return "run", ""
    try:
        info = file_info(path)
    except OutputError as err:
        return "fail", f"OutputError: {err}"
    try:
        stored = stored_scene(path, info["scene"])
    except OutputError:
        return "force", "stored scene unreadable"
    refined = _refined_from(info["attrs"], scene)
    same = ({k: v for k, v in stored.items() if k != "output.path" and k not in refined}
            == {k: v for k, v in scene.items() if k != "output.path" and k not in refined}
            and info["attrs"].get("version") == __version__
            and _table_hashes(info["attrs"].get("tables", "{}"))
            == _table_hashes(table_record(scene)))
    if info["status"] == "running":
        return "fail", f"OutputError: '{path}' is being written by another stzfield process"
    if same and info["status"] == "complete":
        a = info["attrs"]
        unfinished = (a.get("accuracy_state") == "interrupted" if scene["accuracy.target"] > 0
                      else scene["accuracy.estimate"] and not a.get("error_estimate"))
        return ("estimate", "its error estimate was not finished") if unfinished else ("reuse", "")
    if same and info["status"] in RESUMABLE_STATUS and info["checkpoint"] is not None:
        return "resume", info["status"]
    return "force", "a different case" if not same else info["status"]


def _refined_from(attrs, scene) -> tuple:
    """The keys an ``accuracy.target`` refinement changed, if the file is such a run's
    final state that started from ``scene``'s settings (its accuracy_history says so)."""
    try:
        history = json.loads(attrs.get("accuracy_history") or "[]")
    except ValueError:
        return ()
    if scene["accuracy.target"] > 0 and attrs.get("accuracy_state") in ("met", "unmet",
                                                                      "interrupted") \
            and history and history[0].get("rtol") == scene["solver.rtol"] \
            and history[0].get("atol") == scene["solver.atol"] \
            and history[0].get("n") == scene["grid.n"]:
        return ("solver.rtol", "solver.atol", "grid.n")
    return ()


def _table_hashes(text):
    try:
        return {k: v.get("sha256") for k, v in json.loads(text).items()}
    except (ValueError, AttributeError):
        return None


def output_path(scene: Scene, out=None) -> Path:
    """``out``, else output.path, else output/<scene name>[__<overrides>].h5 (so variants
    of one scene made with different --set values do not share a file)."""
    path = out if out is not None else scene["output.path"] or \
        Path("output") / f"{variant_name(scene.name, scene.overrides)}.h5"
    path = checked_path(path)
    if path.suffix.lower() not in (".h5", ".hdf5"):
        raise OutputError(f"output file '{path}': the name must end in .h5 or .hdf5")
    return path


def table_record(scene: Scene) -> str:
    """JSON of the table files a scene reads: path, sha256 and text (so the output file
    alone reproduces the run)."""
    out = {}
    for key, used in (("initial.table", scene["initial.profile"] == "table"),
                      ("effects.vibration.profile_table", scene["effects.vibration.enabled"]
                       and scene["effects.vibration.profile"] == "table")):
        if used:
            try:
                data = Path(scene[key]).read_bytes()
            except OSError as err:
                raise OutputError(f"scene key '{key}' = {scene[key]!r}: cannot read the table "
                                  f"({err.strerror}); a stored run keeps its text in the "
                                  "file's 'tables' attribute") from None
            out[key] = {"path": scene[key], "sha256": hashlib.sha256(data).hexdigest(),
                        "text": data.decode(errors="replace")}
    return json.dumps(out)


def check_size(scene: Scene, allow_large=False, notice=True, label="this run") -> float:
    """Estimated output size [bytes]; SceneError above LARGE_BYTES unless allowed (the
    message names the run as ``label``)."""
    rows, size = estimate_size(scene)
    what = (f"about {_bytes(size)} ({rows:.3g} samples x {scene['grid.n']} cells; "
            f"output.dt = {scene['output.dt'] or scene['loading.duration'] / 1000:g} s, "
            "loading.duration = "
            f"{scene['loading.duration']!r} s, grid.n = {scene['grid.n']})")
    if size > LARGE_BYTES and not allow_large:
        raise SceneError(f"{label} would write {what}, above the limit of "
                         f"{_bytes(LARGE_BYTES)}: raise output.dt or output.dmu, set "
                         "output.profile_dt" + (" (every sample keeps its N + 1 cell edges on "
                                                "a moving mesh)" if scene["grid.spacing"]
                                                == "moving" else "")
                         + ", lower grid.n or loading.duration, or pass --allow-large "
                         "(allow_large=True)")
    if size > NOTICE_BYTES and notice:
        print(f"stzfield: this run will write {what}", file=sys.stderr)
    return size


def _bytes(x):
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if x < 1000 or unit == "PB":
            return f"{x:.3g} {unit}"
        x /= 1000


def prepare(scene: Scene, allow_large=False, notice=False):
    """(vibration, model, y0, table record) of a scene, after every check that needs
    more than the schema (tables, the initial profile on the grid, the output size)."""
    vib = Vibration(scene)
    if scene["grid.spacing"] == "moving":
        from .moving import MeshModel

        model = MeshModel.of(scene)
    else:
        model = build_model(scene, vib)
    y0 = initial_vector(scene, model)
    tables = table_record(scene)
    check_size(scene, allow_large, notice=notice)
    return vib, model, y0, tables


def _check_target(path: Path, scene: Scene, overwrite: bool):
    """May a new run write ``path``? OutputError if not (before and under the lock)."""
    try:
        if path.is_dir():
            raise OutputError(f"output file '{path}' is a directory")
        if not path.exists():
            return
    except OSError as err:
        if isinstance(err, OutputError):
            raise
        raise OutputError(f"output file '{path}': {err.strerror}") from None
    even = " even with --force (overwrite=True)" if overwrite else ""
    try:
        info = file_info(path)
    except OutputError as err:
        raise OutputError(f"'{path}' exists and is not a readable stzfield output file ({err}); "
                          f"refusing to overwrite it{even}: choose another output file") from None
    if info["status"] == "running":
        raise OutputError(f"'{path}' is being written by another stzfield process; wait for it "
                          "to finish or choose another output file")
    if not overwrite:
        hint = ""
        if info["status"] in RESUMABLE_STATUS:
            try:
                stored = stored_scene(path, info["scene"])
            except OutputError:
                stored = None
            other = {k for k in scene if k != "output.path" and k not in RESUMABLE}
            if stored is not None and all(scene[k] == stored[k] for k in other):
                sets = "".join(f" --set {k}={scene[k]!r}" for k in RESUMABLE
                               if scene[k] != stored[k])
                hint = f", or --resume {path}{sets} to continue it"
            else:
                hint = ("; it holds another scene (stzfield scene FILE shows it), so --resume "
                        "would continue that one, not this")
        raise OutputError(f"'{path}' exists ({info['status']}, t = {info['t_reached']:.6g} s); "
                          f"pass --force (overwrite=True) to replace it{hint}")


def _resume_source(resume, overrides):
    """(path, scene, checkpoint) of a file to resume, after every check."""
    path = checked_path(resume)
    info = file_info(path)
    if info["format"] < FORMAT:
        raise OutputError(f"'{path}' was written by stzfield {info['attrs'].get('version', '?')} "
                          "(no checkpoint); it cannot be resumed: run its scene again")
    status = info["status"]
    if status == "complete":
        raise OutputError(f"'{path}': run is already complete; nothing to resume")
    if status == "running":
        raise OutputError(f"'{path}' is being written by another stzfield process")
    if info["checkpoint"] is None:
        raise OutputError(f"'{path}' has no valid checkpoint (damaged); run its scene again")
    pairs = as_pairs(overrides)
    for key, _ in pairs:
        if key not in RESUMABLE:
            raise SceneError(f"--set {key}: a resumed run keeps its physics and grid; only "
                             + ", ".join(RESUMABLE) + " may change")
    scene = stored_scene(path, info["scene"]).derive(pairs, info["scene_name"] or path.stem,
                                                     strict=False)
    check_tables(path, info["attrs"], scene)
    _check_state(path, scene, info["checkpoint"].y)
    return path, scene, info["checkpoint"]


def _check_state(path, scene, y):
    """OutputError unless the checkpoint's state y is one a run can be in: its size for
    the grid, finite, χ > 0 and (a moving mesh) the nodes in order inside the layer."""
    n, moving = scene["grid.n"], scene["grid.spacing"] == "moving"
    if y.size != (2 * n + 1 if moving else n + 2):
        ok = False
    elif moving:
        from .moving import valid

        ok = valid(np.ascontiguousarray(y, dtype=float), scene["loading.h"])
    else:
        ok = bool(np.all(np.isfinite(y)) and np.all(y[:n] > 0))
    if not ok:
        raise OutputError(f"'{path}' is damaged: its checkpoint holds a state no run can be in "
                          "(its size, a non-finite value, χ <= 0 or cell edges out of order); "
                          "run its scene again")


def check_tables(path, attrs, scene):
    """OutputError unless every table the scene reads is the one the run in ``path`` read
    (its sha256 in the file's 'tables' attribute)."""
    before = json.loads(attrs.get("tables", "{}") or "{}")
    for key, now in json.loads(table_record(scene)).items():
        if before.get(key, {}).get("sha256") != now["sha256"]:
            raise OutputError(f"'{path}': the table of {key} ({now['path']}) changed since the "
                              "run was made; restore it (its text is stored in the file's "
                              "'tables' attribute) or run the scene again")


class _Stop:
    """SIGINT / SIGTERM raise a flag (checked after each step or compiled chunk) instead
    of an exception at a random place; a second SIGINT raises KeyboardInterrupt at once,
    except while ``shielded`` (once the run stops, or ends, until its file is finished
    whole: a few milliseconds; ``run`` then reports the signal). Handlers are installed
    only in the main thread (signals cannot be caught elsewhere)."""

    def __init__(self, wall_limit=None):
        self.signum = None
        self.reason = None
        self.shielded = False
        self.deadline = time.monotonic() + wall_limit if wall_limit else math.inf
        self.old = {}
        self.limit = self.setup = None  # the run's whole wall limit and its set-up [s]

    def why(self) -> str:
        """What stopped the run, with the set-up's share of a wall-time limit."""
        if self.reason or self.signum is not None or self.limit is None:
            return self.reason or signal_name(self.signum)
        return (f"the wall-time limit of {self.limit:g} s (the set-up before the first step, "
                f"mostly loading the compiled kernels, took {self.setup:.2g} s of it)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handler)
            if SWALLOWED:  # a signal during the set-up that C code swallowed: stop at once
                self.signum = getattr(SWALLOWED.pop(), "signum", None) or signal.SIGINT
        return self

    def __exit__(self, *exc):
        for sig, handler in self.old.items():
            signal.signal(sig, handler)

    def _handler(self, signum, frame):
        if self.signum == signal.SIGINT and signum == signal.SIGINT and not self.shielded:
            raise KeyboardInterrupt
        self.signum = signum

    def requested(self) -> bool:
        return (self.signum is not None or self.reason is not None
                or time.monotonic() > self.deadline)


class _Progress:
    """A bar in simulated time: t / duration [ms], elapsed and remaining wall time, and the
    layer's current slip rate; redrawn at most 5 times a second (tqdm on stderr). Once, a
    line if the pace of the last ``SLOW_AFTER`` seconds would need more than ``SLOW_LEFT``
    seconds to finish (a scene whose steps have become tiny looks stalled)."""

    SLOW_AFTER, SLOW_LEFT = 60.0, 86400.0

    def __init__(self, enabled, t0, T, name):
        self.bar = None
        self.T, self.warned = T, False
        self.marks = [(time.monotonic(), t0)]  # (wall, t) about every SLOW_AFTER / 10
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=T * 1e3, initial=t0 * 1e3, desc=name, unit="ms",
                            file=sys.stderr, dynamic_ncols=True, mininterval=0.2,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| t = {n:.4g}/"
                                       "{total:.4g} ms [{elapsed}<{remaining}]{postfix}")
        self.last = 0.0

    def update(self, t, rate):
        if self.bar is None or time.monotonic() - self.last < 0.2:
            return
        self.last = time.monotonic()
        self.bar.n = t * 1e3
        self.bar.set_postfix_str(f"slip rate {rate:.3g} m/s", refresh=True)
        if self.warned:
            return
        if self.last - self.marks[-1][0] >= self.SLOW_AFTER / 10:
            self.marks.append((self.last, t))
        while len(self.marks) > 1 and self.last - self.marks[1][0] >= self.SLOW_AFTER:
            self.marks.pop(0)  # the oldest mark still SLOW_AFTER or more ago
        since, t_then = self.marks[0]
        spent = self.last - since
        if spent >= self.SLOW_AFTER:
            left = (self.T - t) * spent / (t - t_then) if t > t_then else math.inf
            if left > self.SLOW_LEFT:
                self.warned = True
                self.bar.write(f"stzfield: at its pace of the last {spent:.0f} s this run "
                               f"needs about {left / 3600:.3g} h more (t = {t:.6g} s); Ctrl-C "
                               "or --wall-limit stops it resumably", file=sys.stderr)

    def close(self, t=None, rate=None):
        if self.bar is not None:
            if t is not None:
                self.bar.n = t * 1e3
            if rate is not None:
                self.bar.set_postfix_str(f"slip rate {rate:.3g} m/s", refresh=False)
            self.bar.close()


class _Stopped(Exception):
    """Raised between steps once a stop was requested (py-pde's controller passes
    exceptions on; it would swallow a KeyboardInterrupt)."""


def run(scene: Scene | str | Path | None = None, out: str | Path | None = None,
        progress: bool = True, trackers=(), resume: str | Path | None = None,
        overrides=(), overwrite: bool = False, allow_large: bool = False,
        wall_limit: float | None = None, accuracy: bool = True) -> Path:
    """Solve a scene and write its HDF5 file; returns the file's path.

    ``scene`` is a ``Scene``, a TOML path, or None for the embedded default scene;
    ``overrides`` are 'section.key=value' strings applied on top. ``out`` defaults to
    ``output_path(scene)``. An existing file is replaced only with ``overwrite=True``
    and only if it is a stzfield output file. ``trackers`` are extra py-pde trackers
    (they see the state [χ, μ] at their times). Runs estimated to write more than 2 GB
    need ``allow_large=True``. ``wall_limit`` [s] stops the run (resumably) after that
    much wall time (its error estimate included). A scene with accuracy.estimate or
    accuracy.target gets its error estimate (``accuracy.after_run``) once complete;
    ``accuracy=False`` skips that.

    ``resume=FILE`` continues an interrupted, failed or killed run from its checkpoint,
    with the scene stored in FILE; only solver tolerances and method and the sampling
    keys may be overridden. Errors: SceneError, OutputError (before any computation),
    SolverError, RunInterrupted; each leaves the file truthful and resumable.
    """
    if wall_limit is not None and not (isinstance(wall_limit, (int, float))
                                       and math.isfinite(wall_limit) and wall_limit > 0):
        raise SceneError(f"wall_limit = {wall_limit!r}: a number of seconds > 0, or None")
    for name, value in (("overwrite", overwrite), ("allow_large", allow_large),
                        ("accuracy", accuracy), ("progress", progress)):
        if not isinstance(value, (bool, np.bool_)):
            raise SceneError(f"{name} = {value!r}: True or False")
    if resume is not None and (scene is not None or out is not None or overwrite):
        raise SceneError("resume=FILE continues FILE with its stored scene: give no scene, out "
                         "or overwrite with it")
    started = time.monotonic()
    checkpoint = None
    if resume is not None:
        path, scene, checkpoint = _resume_source(resume, overrides)
    else:
        if not isinstance(scene, Scene):
            scene = load_scene(scene, overrides)
        elif overrides:
            scene = scene.derive(overrides)
        path = output_path(scene, out)
    vib, model, y0, tables = prepare(scene, allow_large, notice=progress)
    if accuracy and (scene["accuracy.estimate"] or scene["accuracy.target"] > 0):
        from .accuracy import check_companions

        check_companions(scene, allow_large, "accuracy.estimate" if scene["accuracy.estimate"]
                         else "accuracy.target")
    if trackers and not model.layout.uniform:
        raise SceneError(f"scene key 'grid.spacing' = {scene['grid.spacing']!r}: py-pde trackers "
                         "see uniform grids only; run without trackers or with grid.spacing = "
                         "'uniform'")
    if resume is None:
        _check_target(path, scene, overwrite)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"cannot create the folder of '{path}': {err.strerror}") from None
    budget = max(1e-9, wall_limit - (time.monotonic() - started)) if wall_limit else None
    with _Stop(budget) as stop, WriterLock(path):
        stop.limit, stop.setup = wall_limit, time.monotonic() - started
        if resume is None:
            _check_target(path, scene, overwrite)
        else:
            path, scene, checkpoint = _resume_source(resume, overrides)
        _solve(scene, path, model, vib, y0, checkpoint, tables, progress, trackers, stop,
               None if allow_large else RUN_SIZE_LIMIT)
        if stop.signum is not None:  # it came after the last step, while the file was finished
            later = (f"; its error estimate did not start: stzfield estimate {path}" if accuracy
                     and (scene["accuracy.estimate"] or scene["accuracy.target"] > 0) else "")
            raise RunInterrupted(f"{signal_name(stop.signum)} came as the run ended; '{path}' "
                                 f"is complete{later}", stop.signum)
    if accuracy and (scene["accuracy.estimate"] or scene["accuracy.target"] > 0):
        from . import accuracy as acc

        if progress:
            print("stzfield: estimating errors from companion runs ...", file=sys.stderr)
        result = acc.after_run(path, scene, wall_limit=None if not wall_limit else
                               wall_limit - (time.monotonic() - started),
                               allow_large=allow_large)
        if progress:
            print(acc.summary(result), file=sys.stderr)
    return path


def _under_py_pde(model, integ, on_step, y_start, t0, T, trackers, stop):
    """Drive the integrator under py-pde's controller, so py-pde trackers see the run (the
    integrator steps as it would alone: results do not depend on tracker times). Without
    trackers the run does not import py-pde (about 0.7 s of start-up)."""
    import pde

    from .pde import GougePDE, STZSolver

    eq = GougePDE(model)
    solver = STZSolver(eq, integrator=integ, on_step=on_step)
    controller = pde.Controller(solver, t_range=(t0, T), tracker=list(trackers))
    lay = model.layout
    controller.run(eq.make_state(lay.chi(y_start), lay.mu(y_start)))
    reason = controller.info.get("stop_reason")
    if reason == "User interrupted simulation":  # py-pde swallowed a KeyboardInterrupt
        raise KeyboardInterrupt
    if reason != "Reached final time":
        stop.reason = f"a py-pde tracker ({reason})"
        raise _Stopped


def segmented(scene: Scene, model, vib: Vibration, t0: float, y: np.ndarray,
              first_step=None) -> Segmented:
    """The integrator of a run from (t0, y) to loading.duration: it stops at every switch
    of the forcing and there sets the new segment's ρ, v and p (μ rescaled at a step of p:
    the state at a step's time is the one before the step)."""
    T = scene["loading.duration"]
    load = model.loading

    def start_segment(t, y):
        model.set_segment(*vib.segment(t))
        model.set_loading(*load.segment(t), load.amplitude, load.omega)
        set_pressure(model, scene, load, t)
        jump = load.p_jump(t)
        if jump != 1.0:
            y = y.copy()
            y[y.size - 2] *= jump  # μ, on a fixed grid and on the moving mesh
        return y

    breaks = sorted({*vib.breaks(t0, T), *load.breaks(t0, T)})
    build = None
    if scene["grid.spacing"] == "moving":
        from .moving import MovingRodas4 as build
    return Segmented(scene["solver.method"], model, t0, y, T, scene["solver.rtol"],
                     scene["solver.atol"], breaks=breaks, start=start_segment,
                     first_step=first_step, build=build)


def fixed_grid_only(scene: Scene, who: str):
    """SceneError (before any compute) for a moving-mesh scene in ``who``, which runs on
    fixed grids only."""
    if scene["grid.spacing"] == "moving":
        raise SceneError(f"scene key 'grid.spacing' = 'moving': {who} runs fixed grids only; "
                         "use 'uniform' or 'refined' (stzfield run takes 'moving')")


def simulate(scene: Scene | str, times, wall_limit: float | None = None,
             rates: bool = True, extrema: bool = False) -> dict:
    """One run of ``scene`` read at ``times`` [s] (sorted, within [0, loading.duration])
    from the integrator's continuous extension, without an output file: ``t``, ``mu`` [-],
    ``p`` [Pa], ``slip`` [m], ``slip_rate`` [m/s] = h⟨γ̇pl⟩ and ``chi`` (times × cells), and
    the solver ``stats``. The same integration as ``run`` (a stored sample at one of the
    times equals it bit for bit). SolverError if the run fails, TimeoutError after
    ``wall_limit`` seconds. ``rates=False`` leaves the slip rate out (NaN; it costs a
    plastic-rate evaluation per time). ``extrema=True`` adds ``extrema``: (2, k) times and
    values of every maximum and minimum of μ inside a step, located on the continuous
    extension as the sampler does (stress peaks between the requested times)."""
    scene = load_scene(scene) if isinstance(scene, str) else scene
    fixed_grid_only(scene, "runner.simulate (and so a fit)")
    times = np.asarray(times, dtype=float)
    T = scene["loading.duration"]
    if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)) or \
            np.any(np.diff(times) < 0) or times[0] < 0 or times[-1] > T:
        raise SceneError(f"simulate: times must be a sorted 1-D array within [0, "
                         f"loading.duration = {T!r} s]")
    vib = Vibration(scene)
    model = build_model(scene, vib)
    y0 = initial_vector(scene, model)
    ys, ps = np.empty((times.size, y0.size)), np.empty(times.size)
    slip_rate = np.full(times.size, np.nan)
    k = 0

    def take(t, y):
        nonlocal k
        ys[k], ps[k] = y, model.pressure(t)
        if rates:
            slip_rate[k] = model.h * model.mean(model.plastic_rate(y, rho=vib.rho(t), t=t))
        k += 1

    while k < times.size and times[k] <= 0.0:
        take(0.0, y0)
    ext = np.empty((64, 2 if extrema else 0))
    pos = np.array([k, 0], dtype=np.int64)  # next time, next extremum (as advance_times)

    def on_step(integ):
        nonlocal ext
        if extrema:
            c0, c1, c2, c3 = integ.mu_cubic()
            nc, *roots = critical_points(c1, 2.0 * c2, 3.0 * c3)
            for th in roots[:nc]:
                if pos[1] == len(ext):
                    ext = grow(ext)
                ext[pos[1]] = (integ.t_old + th * (integ.t - integ.t_old),
                               c0 + th * (c1 + th * (c2 + th * c3)))
                pos[1] += 1
        if fast.rodas4() and (not rates or fast.g_constant(vib)):
            fast.read_step(times, pos, ys, ps, rates, slip_rate)  # the times inside the step
            caught_up(True)
        while k < times.size and times[k] <= integ.t:
            take(times[k], integ.interpolate(times[k]) if times[k] < integ.t else integ.y)
        pos[0] = k

    def caught_up(compiled):
        """k past the times the compiled reads stored (their slip rates Python's unless
        ``compiled``)."""
        nonlocal k
        while k < pos[0]:
            if compiled:
                k += 1
            else:
                take(times[k], ys[k])

    def chunk():
        nonlocal ext
        compiled = rates and fast.g_constant(vib)  # else Python's take() for the rates
        steps, ext = fast.chunk_times(times, pos, ys, ps, ext, compiled, slip_rate)
        caught_up(not rates or compiled)
        return steps

    integ = segmented(scene, model, vib, 0.0, y0)
    fast = Stepper(integ, model)  # compiled chunks where rodas4 can, else a step and on_step
    stepper.integrate(integ, model, wall_limit, until=times[-1], fast=fast, chunk=chunk,
                      on_step=on_step)
    lay = model.layout
    return {"t": times, "mu": ys[:, lay.n], "p": ps, "slip": ys[:, lay.n + 1],
            "slip_rate": slip_rate, "chi": ys[:, :lay.n], "stats": dict(integ.stats),
            **({"extrema": ext[:pos[1]].T.copy()} if extrema else {})}


def _solve(scene, path, model, vib, y0, ck, tables, progress, trackers, stop, size_limit=None):
    """Integrate and write ``path``; the run stops (resumably, as at a wall-time limit) once
    the file passes ``size_limit`` [bytes], which the estimate before the run cannot
    promise: event sampling stores a sample per step while the slip rate jumps."""
    T = scene["loading.duration"]
    t0, y_start = (ck.t, ck.y) if ck else (0.0, y0)
    moving = scene["grid.spacing"] == "moving"
    integ = segmented(scene, model, vib, t0, y_start, ck.h_next if ck else None)
    writer = OutputWriter(path, scene, model, vib.rho_w * vib.profile,
                          attrs={"tables": tables}, resume=path if ck else None)
    # the writer thread pays beside compiled steps only, which release the GIL; beside
    # Python's steps (other methods, the moving mesh, py-pde) it made runs 1-6 % slower
    # (docs/solvers.md)
    writer.stream = (writer.stream and scene["solver.method"] == "rodas4" and not trackers
                     and not moving)
    dt = scene["output.dt"] or T / 1000
    sampler = Sampler(writer, model, vib, dt, scene["output.dmu"], scene["output.dlog_rate"],
                      state=ck.sampler if ck else None, t0=t0,
                      profile_dt=scene["output.profile_dt"])
    prev = dict(ck.stats) if ck else {}
    wall0 = time.perf_counter()

    def stats():
        out = {k: prev.get(k, 0) + v for k, v in integ.stats.items()}
        out["wall_time"] = prev.get("wall_time", 0.0) + time.perf_counter() - wall0
        return out

    def checkpoint(status="running"):
        return Checkpoint(t=integ.t, y=integ.y.copy(), h_next=integ.next_step,
                          sampler=sampler.state, n_samples=writer.total, stats=stats(),
                          status=status)

    state = {"in_sampler": False, "last": ck}

    def on_disk(status):
        """The last checkpoint on disk (with its statistics: a resume continues them), or
        the current state if there is none yet."""
        return replace(state["last"], status=status) if state["last"] else checkpoint(status)

    bar = _Progress(progress, t0, T, scene.name)

    def on_step(integ):
        state["in_sampler"] = True
        sampler(integ)
        state["in_sampler"] = False
        after_step(integ)

    def after_step(integ):
        bar.update(integ.t, sampler.last_rate)
        if writer.flush_due():
            ck = checkpoint()
            writer.flush(ck)
            state["last"] = ck  # only once it is on disk
            if size_limit is not None and os.path.getsize(path) > size_limit:
                stop.reason = (f"the output size limit: '{path}' passed {_bytes(size_limit)} "
                               "(resume with --allow-large, allow_large=True, or raise "
                               "output.dt, output.dmu or output.dlog_rate in a new run)")
        if stop.requested() and integ.t < T:  # after the last step the run is complete
            stop.shielded = True  # from here a second SIGINT waits until the file is whole
            raise _Stopped

    def finish(final: Checkpoint, error=""):
        stop.shielded = True
        bar.close(final.t, sampler.last_rate)
        st = dict(final.stats, t_reached=final.t, method=scene["solver.method"])
        try:
            writer.finish(final, st, error)
        except OutputError:
            writer.abandon()
            raise

    hint = (f"continue with: stzfield run --resume {path}")
    try:
        if ck is None:
            sampler.store(0.0, y0)
            first = checkpoint()
            writer.flush(first)
            state["last"] = first
        if trackers:
            _under_py_pde(model, integ, on_step, y_start, t0, T, trackers, stop)
        # (py-pde stops within its time tolerance of the end)
        fast = (Stepper(integ, model, sampler, writer)
                if scene["solver.method"] == "rodas4" and not moving else None)
        while integ.t < T:
            state["in_sampler"] = True  # a chunk samples as it steps
            steps = fast.chunk() if fast is not None and fast.usable() else 0
            state["in_sampler"] = False
            if steps:
                after_step(integ)
            else:
                integ.step()
                on_step(integ)
    except _Stopped:
        stop.shielded = True
        final = checkpoint("interrupted")
        msg = (f"interrupted by {stop.why()} at t = {final.t:.9g} s of {T:g} s; "
               f"every sample up to there is stored; {hint}")
        finish(final, msg)
        raise RunInterrupted(msg, stop.signum) from None
    except KeyboardInterrupt:
        stop.shielded = True
        final = on_disk("interrupted")
        msg = (f"interrupted at once by a second SIGINT; the file holds every sample up to its "
               f"last checkpoint, t = {final.t:.9g} s of {T:g} s; {hint}")
        finish(final, msg)
        raise RunInterrupted(msg, signal.SIGINT) from None
    except SolverError as err:
        stop.shielded = True
        final = checkpoint("failed")
        fix = ("[--set solver.rtol=...], or a new run with other grid.mesh_* values" if moving
               else "[--set solver.rtol=... --set solver.method=radau]")
        msg = (f"{str(err).rstrip('.')}. Every sample up to t = {final.t:.9g} s is stored; "
               f"{hint} {fix}")
        finish(final, msg)
        raise SolverError(msg) from None
    except OutputError:
        bar.close()
        writer.abandon()
        raise
    except BaseException as err:  # a bug: say so in the file, keep what is consistent
        stop.shielded = True
        final = on_disk("failed") if state["in_sampler"] else checkpoint("failed")
        finish(final, f"{type(err).__name__}: {err}")
        raise
    finish(checkpoint("complete"))
