"""Experiment: do fewer steps go to waste if rodas4 lands its steps on the instants where
cells switch between jammed and flowing?

    python benchmarks/landing.py [--scenes shear_band_seeded,shear_band_h1mm] [--n 256]
        [--rtols 1e-5,1e-6,1e-7]

A cell that starts or stops flowing inside a step puts a kink into the right side (γ̇pl
is continuous with a jump of its derivative at the yield point, eq. A12), and a
fourth-order step across a kink has a large error (``benchmarks/rejections.py``). The
variants here, after a rejected attempt in which cells changed state, bisect the attempt's
own continuous extension for the first instant a cell switches and retry once with the
step that ends just before it or just after it (to 2^-14 of the step), instead of the
controller's shorter step (if the switch lies in 5-90 % of the step). Prints, per scene and
tolerance, attempts, accepted and rejected steps, and the largest error of the event times
(events 1-3) and of μ(t) against a run at rtol/1000, for the standard and the landing
integrators. Integration only (no output file); wall times are of the whole integration.
"""

import argparse
import math
import time

import numpy as np

import stzfield
from stzfield.integrators.base import integrate
from stzfield.integrators.rodas4 import Rodas4
from stzfield.diagnostics import stress_events
from stzfield.runner import build_model, initial_vector

BISECT = 14
AFTER = True  # land just after the switch (else just before)
VARIANTS = {None: 'rodas4', False: 'landing before', True: 'landing after'}


class Landing(Rodas4):
    """Rodas4 whose rejected attempts that switch cells are retried up to the first switch."""

    def _attempt(self, h, t_new, eager):
        res = super()._attempt(h, t_new, eager)
        if res is None or res[1] <= 1.0 or not math.isfinite(res[1]):
            return res
        flowing = self.model.plastic_rate(self.y) != 0.0
        y_new = res[0]
        changed = (self.model.plastic_rate(y_new) != 0.0) != flowing
        if not changed.any():
            return res
        kd0, kd1 = self.kd[0].copy(), self.kd[1].copy()

        def switched(th):
            y = (1 - th) * self.y + th * (y_new + (1 - th) * (kd0 + th * kd1))
            return np.any((self.model.plastic_rate(y)[changed] != 0.0) != flowing[changed])

        lo, hi = 0.0, 1.0
        for _ in range(BISECT):
            mid = 0.5 * (lo + hi)
            if switched(mid):
                hi = mid
            else:
                lo = mid
        side = hi if AFTER else lo
        if 0.05 <= side <= 0.9 and not getattr(self, "landed", False):
            self.land = side  # read by step(): the next attempt ends at the switch
            self.landed = True
            self.stats["landings"] = self.stats.get("landings", 0) + 1
        return res

    def step(self):
        control = self.control
        after_rejection = control.after_rejection

        def landing_rejection(h, e):
            land = getattr(self, "land", None)
            if land is not None:
                self.land = None
                return land * h
            return after_rejection(h, e)

        control.after_rejection = landing_rejection
        self.landed = False
        try:
            super().step()
        finally:
            control.after_rejection = after_rejection


def run(scene, cls, rtol):
    model = build_model(scene)
    integ = cls(model, 0.0, initial_vector(scene, model), scene["loading.duration"],
                rtol=rtol, atol=rtol * 1e-3)
    grid = np.linspace(0.0, scene["loading.duration"], 20001)
    mu = np.empty(grid.size)
    ext_t, ext_mu = [], []
    k = 0
    n = model.n

    def on_step(it):
        nonlocal k
        while k < grid.size and grid[k] <= it.t:
            mu[k] = (it.interpolate(grid[k]) if grid[k] < it.t else it.y)[n]
            k += 1
        c0, c1, c2, c3 = it.mu_cubic()
        from stzfield.sampling import critical_points
        nc, *roots = critical_points(c1, 2.0 * c2, 3.0 * c3)
        for th in roots[:nc]:
            ext_t.append(it.t_old + th * (it.t - it.t_old))
            ext_mu.append(c0 + th * (c1 + th * (c2 + th * c3)))

    mu[0] = initial_vector(scene, model)[n]
    k = 1
    t0 = time.perf_counter()
    integrate(integ, on_step)
    wall = time.perf_counter() - t0
    t = np.concatenate([grid, ext_t])
    m = np.concatenate([mu, ext_mu])
    o = np.argsort(t, kind="stable")
    peaks, _ = stress_events(t[o], m[o])
    return {"wall": wall, "stats": dict(integ.stats), "mu": mu, "times": t[o][peaks][:3]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="shear_band_seeded,shear_band_h1mm")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--rtols", default="1e-5,1e-6,1e-7")
    args = ap.parse_args()
    print("| scene | rtol | integrator | attempts | accepted | rejected | landings | wall [s] "
          "| max event-time error [s] | max abs μ(t) error |\n|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenes.split(","):
        scene = stzfield.load_scene(name, [f"grid.n={args.n}"])
        rtols = [float(r) for r in args.rtols.split(",")]
        ref = run(scene, Rodas4, min(rtols) / 1000)
        for rtol in rtols:
            for cls, after in ((Rodas4, None), (Landing, False), (Landing, True)):
                global AFTER
                AFTER = after
                r = run(scene, cls, rtol)
                st = r["stats"]
                m = min(len(r["times"]), len(ref["times"]))
                et = np.max(np.abs(r["times"][:m] - ref["times"][:m])) if m else math.nan
                em = np.max(np.abs(r["mu"] - ref["mu"]))
                attempts = st["steps"] + st["rejected"]
                print(f"| {name} | {rtol:g} | {VARIANTS[after]} | {attempts} | {st['steps']} | "
                      f"{st['rejected']} | {st.get('landings', 0)} | {r['wall']:.2f} | {et:.2e} | {em:.2e} |",
                      flush=True)


if __name__ == "__main__":
    main()
