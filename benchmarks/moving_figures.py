"""Kymographs of χ(z, t) and γ̇pl(z, t) on the compiled moving mesh (``stzfield.moving``).

    python benchmarks/moving_figures.py [--scene shear_band_seeded] [--n 128]
        [--from 0.004] [--samples 600] [--out docs/img]

writes OUT/moving_<scene>_chi.png and OUT/moving_<scene>_gamma_pl.png: the scene on N
uniform starting cells at rtol 1e-8 with simulate's default mesh (τ = 1 ms, β = 4,
cap 16), sampled at evenly spaced times from --from to the end, every eighth node's path
drawn over the colours. Existing figures of those names are replaced (each written whole
or not at all); Ctrl-C or SIGTERM stops the run in one line, before the figures or
between them (the message then names the one written).
"""

import argparse
import signal
import sys
from pathlib import Path

import numpy as np

import stzfield
from stzfield import moving


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main():
    signal.signal(signal.SIGTERM, _interrupt)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="shear_band_seeded")
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--from", dest="start", type=float, default=0.004)
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--out", default="docs/img")
    args = ap.parse_args()
    out = Path(args.out)
    try:
        if not out.is_dir():
            raise stzfield.SceneError(f"--out {args.out!r}: no such folder")
        scene = stzfield.load_scene(args.scene, [f"grid.n={args.n}", "grid.spacing='uniform'",
                                                 "solver.rtol=1e-8", "solver.atol=1e-11"])
        if not (args.samples >= 2 and 0 <= args.start < scene["loading.duration"]):
            raise stzfield.SceneError(f"--samples {args.samples} (>= 2) and --from {args.start} "
                                      f"(in [0, {scene['loading.duration']}) s) are required")
        moving.check_scene(scene)
    except stzfield.SceneError as e:
        print(f"moving_figures: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    written = []
    try:
        res = moving.simulate(scene, times=np.linspace(args.start, scene["loading.duration"],
                                                       args.samples))
        for field in ("chi", "gamma_pl"):
            name = f"moving_{Path(args.scene).stem}_{field}.png"
            written.append(moving.plot_kymograph(res, out / name, field))
    except stzfield.SolverError as e:
        print(f"moving_figures: {e}", file=sys.stderr)
        raise SystemExit(1) from None
    except KeyboardInterrupt:
        done = f"only {written[0]} written" if written else "no figure written"
        print(f"moving_figures: interrupted; {done}", file=sys.stderr)
        raise SystemExit(130) from None
    print(*written, sep="\n")
    print(f"{res['stats']['steps']} steps, {res['wall']:.1f} s, smallest cell "
          f"{1e6 * res['smallest_cell']:.2f} µm")

if __name__ == "__main__":
    main()
