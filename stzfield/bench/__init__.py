"""What accuracy costs in time: ``stzfield bench`` (``run_bench()``).

Three measurements, written as a markdown report and PNG plots to ``output/bench/``:

1. Time integration (work-precision). For each bench scene and each method, rtol is
   swept from 1e-3 to 1e-10 (atol = 1e-3 rtol). Every run is timed alone (integration
   only, after compilation), then repeated with output on a fixed grid of times. Errors
   are taken against a reference (rodas4 at rtol 1e-11), and the disagreement of a
   second reference (radau at 1e-11) is drawn as the floor. Error measures: the final state
   (max relative error in χ(z) and the absolute error in μ), the whole time series (max
   |Δμ| on the grid), and the event metrics (time of the first slip event, its peak μ and
   its stress drop). A run that fails or exceeds its wall-time budget shows as a missing
   point, and the reason is in the table.
2. Space: error and wall time against N for the seeded shear band, errors against the
   finest grid, with the observed order of convergence.
3. Floor: the measured cost of one right-side evaluation, one Jacobian, one
   factorisation and one linear solve; at each error target, the fewest accepted steps
   any method needed × one right-side evaluation is a time no method of the comparison
   can beat (``report.floor_wall``), and each method's distance from it is shown.
"""

from __future__ import annotations

from pathlib import Path

from .measure import (METHODS, RTOLS, bench_scenes, kernel_costs,  # noqa: F401
                      run_method, scene_accuracy, space_convergence, startup_time,
                      time_integration)
from .report import (floor_wall, plot_report, rewrite_report,  # noqa: F401  (cli)
                     scene_accuracy_report,
                     write_report)


def run_bench(out="output/bench", methods=METHODS, rtols=RTOLS, scenes=None, space_ns=None,
              budget=60.0, startup=True, argv=("stzfield", "bench")):
    """Run the benchmarks and write ``out``/README.md, results.json and the plots."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = bench_scenes() if scenes is None else scenes
    ti = time_integration(scenes, methods, rtols, budget)
    space = space_convergence(space_ns) if space_ns else []
    st = startup_time() if startup else None
    write_report(out, ti, space, st, argv)
    plot_report(out, ti, space)
    return out / "README.md"
