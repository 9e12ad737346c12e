"""Do other step-size controllers save rodas4 work? Work-precision against the standard one.

    python benchmarks/step_controller.py [--scenes shear_band_h1mm,shear_band_seeded,paper_fig4_vibrated]
        [--rtols 1e-4,1e-5,1e-6,1e-7,1e-8] [--controllers standard,predictive,fmax=3,fmax=2]
        [--out FILE.md]

The standard controller (``integrators.base.StepSizeController``) takes the next step
h·0.9 e^{-1/4}. Gustafsson's (Hairer & Wanner, Solving ODEs II, §IV.8, eq. 8.21; the
default of their rodas.f) takes the smaller of that and
h·0.9 (h/h_acc)(e_acc/e²)^{1/4}, h_acc and e_acc those of the previous accepted step, to
predict a growing error before it causes a rejection. Both are run on each scene at each
rtol (atol = rtol·1e-3) with no output file; the error is max |Δμ(t)| on 5001 points over
the whole run against rodas4 at rtol 1e-11, the wall time that of the integration alone.
"""

import argparse
import math
import time

import numpy as np

import stzfield
from stzfield.integrators.base import StepSizeController, integrate
from stzfield.integrators.rodas4 import Rodas4
from stzfield.runner import build_model, initial_vector


class Predictive(StepSizeController):
    """The standard controller with Gustafsson's predictive limit after an accepted step."""

    def __init__(self, order=4):
        super().__init__(order)
        self.h_acc = self.e_acc = math.nan

    def after_accept(self, h, e, rejected):
        fac = self.factor(e)
        if math.isfinite(self.h_acc) and e > 0:
            fac = min(fac, self.safety * (h / self.h_acc) * (e * e / self.e_acc) ** self.exponent)
        self.h_acc, self.e_acc = h, max(1e-2, e)
        return h * (min(1.0, fac) if rejected else min(self.fmax, max(self.fmin, fac)))


def controller(name):
    """The controller a ``--controllers`` entry names."""
    if name == "standard":
        return StepSizeController()
    if name == "predictive":
        return Predictive()
    if name.startswith("fmax="):
        return StepSizeController(fmax=float(name[5:]))
    raise SystemExit(f"unknown controller {name!r}: standard, predictive or fmax=F")


def run(scene, rtol, name, times):
    model = build_model(scene)
    integ = Rodas4(model, 0.0, initial_vector(scene, model), scene["loading.duration"],
                   rtol=rtol, atol=rtol * 1e-3)
    integ.control = controller(name)
    mu = np.empty_like(times)
    mu[0], k = model.layout.mu(integ.y), [1]

    def sample(integ):
        while k[0] < times.size and times[k[0]] <= integ.t:
            mu[k[0]] = model.layout.mu(integ.interpolate(times[k[0]]))
            k[0] += 1

    t0 = time.perf_counter()
    integrate(integ, sample)
    return mu, integ.stats, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="shear_band_h1mm,shear_band_seeded,paper_fig4_vibrated")
    ap.add_argument("--rtols", default="1e-4,1e-5,1e-6,1e-7,1e-8")
    ap.add_argument("--controllers", default="standard,predictive,fmax=3,fmax=2")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    for ctl in args.controllers.split(","):
        controller(ctl)  # an unknown name stops here, before any run
    lines = ["| scene | rtol | controller | accepted | rejected | attempts | wall [s] | "
             "max abs Δμ |", "|---|---|---|---|---|---|---|---|"]
    for name in args.scenes.split(","):
        scene = stzfield.load_scene(name)
        times = np.linspace(0.0, scene["loading.duration"], 5001)
        ref = run(scene, 1e-11, "standard", times)[0]
        for rtol in map(float, args.rtols.split(",")):
            for ctl in args.controllers.split(","):
                mu, st, wall = run(scene, rtol, ctl, times)
                lines.append(f"| {name} | {rtol:g} | {ctl}"
                             f" | {st['steps']} | {st['rejected']} | {st['steps'] + st['rejected']}"
                             f" | {wall:.3f} | {np.max(np.abs(mu - ref)):.3g} |")
                print(lines[-1], flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
