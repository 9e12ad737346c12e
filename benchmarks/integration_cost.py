"""Wall time of whole integrations, without output: what the kernels cost over real runs.

    python benchmarks/integration_cost.py [--repeat 3]

For band, depth-vibration and homogeneous scenes over their whole duration: the least of
--repeat timings of the integration alone (``output_cost.integration_alone``: the run's
integrator, its compiled steps, no sampler, writer or file) and its accepted steps. Run it
with ``PYTHONPATH=<an older checkout>`` to measure that version the same way, in turns
with this one (this machine's speed drifts by tens of per cent over an hour).
"""

import argparse

import stzfield
from output_cost import integration_alone

CASES = [("shear_band_h1mm", []), ("shear_band_h1mm", ["grid.n=512"]), ("shear_band_seeded", []),
         ("vibration_bottom_L0.2mm", []), ("paper_fig4_vibrated", []),
         ("paper_fig4_unvibrated", [])]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"stzfield {stzfield.__version__}\n\n| scene | N | wall [s] | steps |\n|---|---|---|---|")
    for name, over in CASES:
        scene = stzfield.load_scene(name, overrides=over)
        runs = [integration_alone(scene) for _ in range(args.repeat)]
        print(f"| {name} {' '.join(over)} | {scene['grid.n']} | {min(r[0] for r in runs):.4f} "
              f"| {runs[0][1]} |", flush=True)


if __name__ == "__main__":
    main()
