"""From a validated scene to a finished output file: ``run(scene)``."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import numpy as np
import pde

from .laws import pack_params
from .layer import LayerModel
from .output import OutputWriter, Sampler, last_state
from .pde import GougePDE, STZSolver
from .profiles import initial_chi
from .scene import Scene, SceneError, as_pairs, load_scene, make_scene
from .solvers import Segmented, SolverError
from .vibration import Vibration


def build_model(scene: Scene, vibration: Vibration | None = None) -> LayerModel:
    """The discretised layer of a scene at t = 0; effects it does not enable are not
    evaluated. With a schedule, ``model.set_time(t)`` moves ρ(z, t) to time t."""
    p = scene["loading.p"]
    vib = scene["effects.vibration.enabled"]
    diff = scene["effects.diffusion.enabled"]
    v = vibration or Vibration(scene)
    rho0 = v.rho(0.0)
    return LayerModel(
        pack_params(scene.section("material"), p),
        n=scene["grid.n"],
        h=scene["loading.h"],
        v=scene["loading.v"],
        G_p=scene["material.G"] / p,
        rho=rho0,
        inv_chi_tilde=v.inv_chi_tilde(rho0),
        friction=scene["effects.friction_noise.enabled"],
        vibration=vib,
        D0=scene["effects.diffusion.D0"] if diff else 0.0,
        ell=scene["effects.diffusion.length"] if diff else 0.0,
        forcing=v.forcing if vib and scene["effects.vibration.schedule"] != "always" else None,
    )


def initial_vector(scene: Scene, model: LayerModel) -> np.ndarray:
    """y0 = [χ(z, 0), μ(0), slip 0]."""
    return np.r_[initial_chi(scene), scene["initial.mu"], 0.0]


def default_output_path(scene: Scene) -> Path:
    return Path(scene["output.path"] or Path("output") / f"{scene.name}.h5")


RESUMABLE = ("solver.", "output.dt", "output.dmu", "output.dlog_rate")


def run(scene: Scene | str | Path | None = None, out: str | Path | None = None,
        progress: bool = True, trackers=(), resume: str | Path | None = None,
        overrides=()) -> Path:
    """Solve a scene and write its HDF5 file; returns the file's path.

    ``scene`` is a ``Scene``, a TOML path, or None for the embedded default scene;
    ``overrides`` are 'section.key=value' strings applied on top. ``trackers`` are extra
    py-pde trackers (they see the state [χ, μ] at their times).

    ``resume=FILE`` continues an unfinished run (killed, interrupted or failed) from the
    last sample stored in FILE, with the scene stored there; only solver and sampling
    keys may be overridden. A failure or interrupt stores the last accepted state, marks
    the file 'failed' and re-raises with a hint on how to resume.
    """
    prev_stats: dict = {}
    if resume is not None:
        toml_text, name, t0, y0, status, prev_stats = last_state(resume)
        if status == "complete":
            raise SceneError(f"{resume}: run is already complete; nothing to resume")
        pairs = as_pairs(overrides)
        for key, _ in pairs:
            if not key.startswith(RESUMABLE):
                raise SceneError(f"--set {key}: a resumed run keeps its physics; only "
                                 "solver.* and output.dt/dmu/dlog_rate may change")
        scene = make_scene(tomllib.loads(toml_text), pairs, name=name)
        path = Path(resume)
    else:
        if not isinstance(scene, Scene):
            scene = load_scene(scene, overrides)
        elif overrides:
            scene = make_scene(scene.to_dict(), overrides, scene.name)
        path = Path(out) if out else default_output_path(scene)
    vib = Vibration(scene)  # validates profile tables before any file is written
    model = build_model(scene, vib)
    if resume is None:
        t0, y0 = 0.0, initial_vector(scene, model)  # validates the profile before any file
    duration = scene["loading.duration"]

    def start_segment(t):
        model.set_time(t)
        return vib.time_dependent(t)

    integ = Segmented(scene["solver.method"], model, t0, y0, duration, scene["solver.rtol"],
                      scene["solver.atol"], breaks=vib.breaks(t0, duration), start=start_segment)
    writer = OutputWriter(path, scene, model, vib, resume=resume is not None)
    dt = scene["output.dt"] or duration / 1000
    sampler = Sampler(writer, dt, scene["output.dmu"], scene["output.dlog_rate"])
    if resume is None:
        sampler.store(0.0, y0)
    else:
        sampler.last_mu, sampler.last_lr = y0[model.n], sampler._log_rate(y0)
    sampler.start_after(t0)
    eq = GougePDE(model)
    solver = STZSolver(eq, integrator=integ, on_step=sampler)
    tracker = list(trackers) + (["progress"] if progress else [])
    controller = pde.Controller(solver, t_range=(t0, duration), tracker=tracker or None)
    wall0 = time.perf_counter()
    status, error = "failed", ""
    try:
        controller.run(eq.make_state(y0[: model.n], y0[model.n]))
        status = "complete"
    except BaseException as err:  # whatever stops the run, the file says so
        if integ.t > t0:
            writer.append(integ.t, integ.y)  # the last good state, for --resume
        error = (f"{type(err).__name__}: {err}. Every sample up to t = {integ.t:.9g} s is "
                 f"stored; continue with: stzfield run --resume {path} "
                 "[--set solver.rtol=... --set solver.method=radau]")
        if isinstance(err, (SolverError, KeyboardInterrupt)):
            raise type(err)(error) from err
        raise
    finally:
        stats = dict(integ.stats, wall_time=time.perf_counter() - wall0)
        for key, value in prev_stats.items():
            if key in stats:
                stats[key] += value  # a resumed run adds to the earlier counts
        stats.update(t_reached=integ.t, method=scene["solver.method"])
        writer.finish(status, stats, error)
    return path
