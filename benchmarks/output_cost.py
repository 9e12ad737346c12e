"""What a run's output costs next to its integration, per accepted step, and the file size.

    python benchmarks/output_cost.py [--repeat 3]

Runs whole ``stzfield.run`` calls (warm kernel cache, the best of --repeat) of the
homogeneous paper scene (N = 1) and the h = 1 mm band scene at N = 128 and 1024 (each
also with profiles every millisecond, ``output.profile_dt = 1e-3``), and
splits the wall time by timing, around each call, the integrator's steps, the sampler
(which states to store, and their γ̇pl) and the writer (buffering, the flushes to HDF5
with the localization diagnostics, closing). Prints µs per accepted step for each part,
the output's share of the integration, and the file size per simulated second. Run it
with ``PYTHONPATH=<an older checkout>`` to measure that version the same way (cases with
keys it does not know are skipped).
"""

import argparse
import tempfile
import time
from pathlib import Path

import stzfield
from stzfield import output, sampling
from stzfield.integrators import rodas4

CASES = [("paper_fig4_unvibrated", []), ("shear_band_h1mm", []),
         ("shear_band_h1mm", ["output.profile_dt=1e-3"]), ("shear_band_h1mm", ["grid.n=1024"]),
         ("shear_band_h1mm", ["grid.n=1024", "output.profile_dt=1e-3"])]
PARTS = {"step": [(rodas4.Rodas4, "step")], "sampler": [(sampling.Sampler, "__call__")],
         "writer": [(output.OutputWriter, name) for name in ("append", "flush", "finish")]}


def _instrument(acc):
    for key, where in PARTS.items():
        for cls, name in where:
            f = getattr(cls, name)

            def timed(self, *a, _f=f, _key=key, **k):
                t0 = time.perf_counter()
                try:
                    return _f(self, *a, **k)
                finally:
                    acc[_key] += time.perf_counter() - t0
            setattr(cls, name, timed)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    acc = dict.fromkeys(PARTS, 0.0)
    _instrument(acc)
    print(f"stzfield {stzfield.__version__} ({Path(stzfield.__file__).parent})\n")
    print("| scene | options | N | steps | integration [µs/step] | sampler [µs/step] | writer [µs/step] "
          "| output / integration | file [MB per simulated s] |\n|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, over in CASES:
            try:
                scene = stzfield.load_scene(name, overrides=over)
            except stzfield.SceneError as err:
                print(f"| {name} | {' '.join(over)} | skipped: {err} |")
                continue
            best = None
            for r in range(args.repeat + 1):  # the first warms the kernel cache
                path = Path(tmp) / f"{name}-{len(over)}-{scene['grid.n']}-{r}.h5"
                for k in acc:
                    acc[k] = 0.0
                stzfield.run(scene, path, progress=False)
                if r and (best is None or sum(acc.values()) < sum(best.values())):
                    best = dict(acc)
                    d = stzfield.read_output(path)
                    steps = int(d["attrs"]["solver_steps"])
                    size = path.stat().st_size
            us = {k: 1e6 * v / steps for k, v in best.items()}
            share = (us["sampler"] + us["writer"]) / us["step"]
            print(f"| {name} | {' '.join(over) or '-'} | {scene['grid.n']} | {steps} | {us['step']:.1f} | "
                  f"{us['sampler']:.1f} | {us['writer']:.1f} | {share:.2f} | "
                  f"{size / 1e6 / scene['loading.duration']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
