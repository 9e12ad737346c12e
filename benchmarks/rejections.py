"""Where rejected steps come from: cells that switch between jammed and flowing.

    python benchmarks/rejections.py [--scene shear_band_seeded] [--n 256] [--rtol 1e-6]

Integrates the scene with rodas4 (no output file) and, for every attempted step, counts
the cells whose plastic rate changes between zero and non-zero from the step's start to
its end. Prints how many accepted and rejected attempts switch cells, the error norms of
the rejected attempts, the step-size ratio that follows a rejection, how many attempts
each step needed, how the first rejected attempt of a step compares with the step
accepted before it, and the Jacobian evaluations against one per attempt (a rejected attempt
reuses the Jacobian of its step's start).
"""

import argparse

import numpy as np

import stzfield
from stzfield.integrators.base import integrate
from stzfield.integrators.rodas4 import Rodas4
from stzfield.runner import build_model, initial_vector


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_seeded")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--rtol", type=float, default=1e-6)
    args = ap.parse_args()
    scene = stzfield.load_scene(args.scene, [f"grid.n={args.n}"])
    model = build_model(scene)
    integ = Rodas4(model, 0.0, initial_vector(scene, model), scene["loading.duration"],
                   rtol=args.rtol, atol=args.rtol * 1e-3)
    attempt, log = integ._attempt, []

    def logged(h, *args):
        res = attempt(h, *args)
        if res is not None:
            before = model.plastic_rate(integ.y) != 0
            after = model.plastic_rate(res[0]) != 0
            log.append((integ.t, h, res[1], int(np.sum(before != after))))
        return res

    integ._attempt = logged
    integrate(integ)
    acc = [r for r in log if r[2] <= 1]
    rej = [r for r in log if r[2] > 1]
    ratios = [b[1] / a[1] for a, b in zip(log, log[1:]) if a[2] > 1 and b[0] == a[0]]
    err = np.array([r[2] for r in rej])
    print(f"{args.scene}, N = {args.n}, rtol {args.rtol:g}: {len(log)} attempts, "
          f"{len(rej)} rejected ({100 * len(rej) / len(log):.0f} %)")
    print(f"accepted attempts that switch a cell: {sum(r[3] > 0 for r in acc)} of {len(acc)}")
    print(f"rejected attempts that switch a cell: {sum(r[3] > 0 for r in rej)} of {len(rej)}")
    print("error norm of rejected attempts, 10/50/90 %: "
          + " / ".join(f"{q:.3g}" for q in np.quantile(err, [0.1, 0.5, 0.9])))
    print("next step / rejected step, 10/50/90 %: "
          + " / ".join(f"{q:.2f}" for q in np.quantile(ratios, [0.1, 0.5, 0.9])))
    tries, growth, h_acc, i = {}, [], None, 0
    while i < len(log):  # the attempts of one step share its start time
        j = i
        while j < len(log) and log[j][0] == log[i][0]:
            j += 1
        nrej = sum(r[2] > 1 for r in log[i:j])
        tries[nrej] = tries.get(nrej, 0) + 1
        if nrej and h_acc:
            growth.append(log[i][1] / h_acc)
        h_acc, i = log[j - 1][1], j
    print("steps by rejected attempts before the accepted one: "
          + ", ".join(f"{k}: {v}" for k, v in sorted(tries.items())))
    print("first rejected attempt / the step accepted before it, 10/50/90 %: "
          + " / ".join(f"{q:.2f}" for q in np.quantile(growth, [0.1, 0.5, 0.9])))
    njev = integ.stats["njev"]
    print(f"Jacobian evaluations: {njev} for {len(log)} attempts "
          f"({100 * (1 - njev / len(log)):.0f} % fewer than one per attempt)")


if __name__ == "__main__":
    main()
