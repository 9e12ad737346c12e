"""Command line: a thin layer over ``stzfield.run``, ``stzfield.plots.plot_run``."""

from __future__ import annotations

import argparse
import sys

from .scene import SceneError, load_scene, parse_set, schema_table
from .solvers import SolverError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="stzfield", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="solve a scene and write its HDF5 file")
    r.add_argument("scene", nargs="?", help="scene TOML file (default: the embedded default scene)")
    r.add_argument("-o", "--out", help="output HDF5 file (default: output.path or output/<scene>.h5)")
    r.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene key (repeatable)")
    r.add_argument("--plot", action="store_true", help="also write the plots")
    r.add_argument("--resume", metavar="OUT.h5",
                   help="continue an unfinished run from its last stored state")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    pl = sub.add_parser("plot", help="write PNG plots next to each output file")
    pl.add_argument("files", nargs="+")
    pl.add_argument("--compare", metavar="PNG", help="also overlay all files in one PNG")
    pl.add_argument("--log-time", action="store_true", help="logarithmic time axis")
    pl.add_argument("--times", metavar="T1,T2,...", help="times [s] of the χ(z), γ̇pl(z) profiles")
    sw = sub.add_parser("sweep", help="run a scene for every combination of varied keys")
    sw.add_argument("scene", help="base scene TOML file")
    sw.add_argument("--vary", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                    required=True, help="a varied key and its values (repeatable)")
    sw.add_argument("--zip", action="store_true",
                    help="listed combinations (i-th values together) instead of the grid")
    sw.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a key of the base scene (repeatable)")
    sw.add_argument("--scheduler", help="address of an existing Dask scheduler")
    sw.add_argument("--workers", type=int, default=2, help="local Dask workers (default 2)")
    sw.add_argument("--baseline", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="the case clock advance is measured against")
    sw.add_argument("-o", "--out", help="output folder (default output/sweep_<scene>)")
    pp = sub.add_parser("paper", help="regenerate the paper's Figs. 1, 3, 4, 5 in output/paper")
    pp.add_argument("-o", "--out", default="output/paper")
    pp.add_argument("--scheduler", help="address of an existing Dask scheduler")
    pp.add_argument("--workers", type=int, default=2)
    bn = sub.add_parser("bench", help="work-precision, space convergence and cost floor")
    bn.add_argument("-o", "--out", default="output/bench")
    bn.add_argument("--quick", action="store_true",
                    help="rtol 1e-4, 1e-6, 1e-8 and N up to 256 only (a few minutes)")
    bn.add_argument("--methods", help="comma-separated subset of " + ",".join(
        ("rodas4", "bdf", "radau", "lsoda", "cvode", "cvode-sparse", "pde-rk")))
    bn.add_argument("--budget", type=float, default=60.0, help="wall-time budget per run [s]")
    bn.add_argument("--no-space", action="store_true", help="skip the grid convergence study")
    bn.add_argument("--report-only", action="store_true",
                    help="rewrite the report and plots from OUT/results.json")
    sub.add_parser("keys", help="print every scene key with default, unit and meaning")
    args = ap.parse_args(argv)

    if args.cmd == "keys":
        print(schema_table())
        return 0
    if args.cmd == "sweep":
        from .sweep import parse_vary, sweep

        try:
            scene = load_scene(args.scene, args.set)
            vary = dict(parse_vary(v) for v in args.vary)
            baseline = dict(parse_set(b) for b in args.baseline) or None
            print(sweep(scene, vary, args.out, zip_values=args.zip, scheduler=args.scheduler,
                        n_workers=args.workers, baseline=baseline))
        except SceneError as err:
            print(f"stzfield: error: {err}", file=sys.stderr)
            return 2
        return 0
    if args.cmd == "bench":
        from .bench import METHODS, RTOLS, rewrite_report, run_bench

        if args.report_only:
            print(rewrite_report(args.out, ["stzfield", "bench"]))
            return 0
        methods = tuple(args.methods.split(",")) if args.methods else METHODS
        rtols = (1e-4, 1e-6, 1e-8) if args.quick else RTOLS
        ns = None if args.no_space else ((32, 64, 128, 256) if args.quick
                                         else (32, 64, 128, 256, 512, 1024, 2048))
        print(run_bench(args.out, methods, rtols, space_ns=ns, budget=args.budget,
                        argv=["stzfield", *sys.argv[1:]] if argv is None else ["stzfield", *argv]))
        return 0
    if args.cmd == "paper":
        from .paper import reproduce

        for p in reproduce(args.out, args.scheduler, args.workers):
            print(p)
        return 0
    if args.cmd == "plot":
        from .plots import plot_compare, plot_run

        times = [float(x) for x in args.times.split(",")] if args.times else None
        for f in args.files:
            for p in plot_run(f, log_time=args.log_time, profile_times=times):
                print(p)
        if args.compare:
            print(plot_compare(args.files, args.compare))
        return 0
    from .run import run

    try:
        if args.resume:
            path = run(resume=args.resume, overrides=args.set, progress=not args.quiet)
        else:
            path = run(load_scene(args.scene, args.set), args.out, progress=not args.quiet)
    except SceneError as err:
        print(f"stzfield: error: {err}", file=sys.stderr)
        return 2
    except SolverError as err:
        print(f"stzfield: solver failed: {err}", file=sys.stderr)
        return 3
    except KeyboardInterrupt as err:
        print(f"stzfield: interrupted: {err}", file=sys.stderr)
        return 130
    print(path)
    if args.plot:
        from .plots import plot_run

        for p in plot_run(path):
            print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
