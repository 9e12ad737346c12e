"""From a validated scene to a finished output file: ``run(scene)``."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pde

from .laws import pack_params
from .layer import LayerModel
from .output import OutputWriter, Sampler
from .pde import GougePDE, STZSolver
from .profiles import initial_chi
from .scene import Scene, load_scene
from .solvers import SolverError, make_integrator


def build_model(scene: Scene) -> LayerModel:
    """The discretised layer of a scene; effects it does not enable are not evaluated."""
    p = scene["loading.p"]
    vib = scene["effects.vibration.enabled"]
    diff = scene["effects.diffusion.enabled"]
    return LayerModel(
        pack_params(scene.section("material"), p),
        n=scene["grid.n"],
        h=scene["loading.h"],
        v=scene["loading.v"],
        G_p=scene["material.G"] / p,
        rho=scene["effects.vibration.rho"] if vib else 0.0,
        inv_chi_tilde=1.0 / scene["effects.vibration.chi_tilde"],
        friction=scene["effects.friction_noise.enabled"],
        vibration=vib,
        D0=scene["effects.diffusion.D0"] if diff else 0.0,
        ell=scene["effects.diffusion.length"] if diff else 0.0,
    )


def initial_vector(scene: Scene, model: LayerModel) -> np.ndarray:
    """y0 = [χ(z, 0), μ(0), slip 0]."""
    return np.r_[initial_chi(scene), scene["initial.mu"], 0.0]


def default_output_path(scene: Scene) -> Path:
    return Path(scene["output.path"] or Path("output") / f"{scene.name}.h5")


def run(scene: Scene | str | Path | None = None, out: str | Path | None = None,
        progress: bool = True, trackers=()) -> Path:
    """Solve a scene and write its HDF5 file; returns the file's path.

    ``scene`` is a ``Scene``, a TOML path, or None for the embedded default scene.
    ``trackers`` are extra py-pde trackers (they see the state [χ, μ] at their times).
    A solver failure leaves the file readable with status 'failed' and re-raises.
    """
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    path = Path(out) if out else default_output_path(scene)
    model = build_model(scene)
    y0 = initial_vector(scene, model)  # validates the profile before any file is written
    duration = scene["loading.duration"]
    integ = make_integrator(scene["solver.method"], model, 0.0, y0, duration,
                            scene["solver.rtol"], scene["solver.atol"])
    writer = OutputWriter(path, scene, model)
    sampler = Sampler(writer, scene["output.dt"] or duration / 1000, scene["output.dmu"],
                      scene["output.dlog_rate"])
    sampler.store(0.0, y0)
    sampler.next_t = sampler.dt
    eq = GougePDE(model)
    solver = STZSolver(eq, integrator=integ, on_step=sampler)
    tracker = list(trackers) + (["progress"] if progress else [])
    controller = pde.Controller(solver, t_range=duration, tracker=tracker or None)
    t0 = time.perf_counter()
    status, error = "complete", ""
    try:
        controller.run(eq.make_state(y0[: model.n], y0[model.n]))
    except (SolverError, KeyboardInterrupt) as err:
        status, error = "failed", str(err) or type(err).__name__
        raise
    finally:
        stats = dict(integ.stats, wall_time=time.perf_counter() - t0,
                     t_reached=integ.t, method=scene["solver.method"])
        writer.finish(status, stats, error)
    return path
