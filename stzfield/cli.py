"""Command line: a thin layer over stzfield's Python calls.

Every user mistake ends in one line on stderr and a non-zero exit status (see
``stzfield.errors`` for the codes); ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from . import errors
from ._version import __version__
from .errors import RunInterrupted, SceneError, StzfieldError

EPILOG = ("exit status: 0 done, 2 bad input or file, 3 solver failed, 4 sweep cases failed, "
          "5 complete but above its accuracy.target, 124 wall-time or output size limit, 130 SIGINT, "
          "143 SIGTERM, 1 internal error")


class UsageError(StzfieldError):
    exit_code = 2


class _Parser(argparse.ArgumentParser):
    def __init__(self, *a, **k):  # no abbreviated options: what is given is what is named
        super().__init__(*a, **{"allow_abbrev": False, **k})

    def error(self, message):
        raise UsageError(f"{message} (see {self.prog} --help)")


def _times(text):
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated times in s") from None
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: times must be finite and >= 0 [s]")
    return values


def _seconds(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number of seconds") from None
    if not (0 < value < math.inf):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number of seconds > 0")
    return value


def _workers(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer from 1 to 256") from None
    if not 1 <= value <= 256:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer from 1 to 256")
    return value


def _values(text):
    """'A:B:N' (N log-spaced values from A to B) or 'V1,V2,...'; every value finite > 0."""
    try:
        if ":" in text:
            a, b, n = text.split(":")
            a, b, n = float(a), float(b), int(n)
            if not (1 <= n <= 400 and a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
                raise ValueError
            import numpy as np

            values = [float(x) for x in np.geomspace(a, b, n)]
        else:
            values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected A:B:N (N from 1 to 400 log-spaced "
                                         "values, A, B > 0) or V1,V2,...") from None
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: values must be finite and > 0")
    return values


LAB_OPTIONS = {"--v": "steady", "--to": "step", "--at": "step", "--holds": "shs",
               "--reshear": "shs"}  # the protocol each option of ``stzfield lab`` is for


def _parser() -> _Parser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    ap = _Parser(prog="stzfield", parents=[common], epilog=EPILOG,
                 description="STZ model of sheared, vibrated fault gouge resolved across the layer.")
    ap.add_argument("--version", action="version", version=f"stzfield {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", parents=[common], help="solve a scene and write its HDF5 file",
                       epilog=EPILOG)
    r.add_argument("scene", nargs="?", help="scene TOML file (default: the embedded default scene)")
    r.add_argument("-o", "--out", help="output HDF5 file (default: output.path, or "
                   "output/<scene>[__<--set values>].h5)")
    r.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene key (repeatable)")
    r.add_argument("--plot", action="store_true", help="also write the plots")
    r.add_argument("--resume", metavar="OUT.h5",
                   help="continue an interrupted, failed or killed run from its checkpoint")
    r.add_argument("--force", action="store_true",
                   help="replace an existing output file (only a stzfield output file), and "
                   "with --plot files of the plots' names that are not plots")
    r.add_argument("--allow-large", action="store_true",
                   help="run even if the output is estimated above 2 GB")
    r.add_argument("--wall-limit", type=_seconds, metavar="SECONDS",
                   help="stop (resumably) after this much wall time, the set-up included "
                   "(loading the compiled kernels: about 1 s, tens of seconds with a cold cache)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    pl = sub.add_parser("plot", parents=[common], help="write PNG plots next to each output file")
    pl.add_argument("files", nargs="+")
    pl.add_argument("--compare", metavar="PNG", help="also overlay all files in one PNG")
    pl.add_argument("--log-time", action="store_true", help="logarithmic time axis")
    pl.add_argument("--times", type=_times, metavar="T1,T2,...",
                    help="times [s] of the χ(z), γ̇pl(z) profiles")
    pl.add_argument("--force", action="store_true",
                    help="replace files of the plots' names that are not plots")
    inf = sub.add_parser("info", parents=[common], help="one line per output file: status, "
                         "progress, samples, solver statistics, estimated error")
    inf.add_argument("files", nargs="+")
    sc = sub.add_parser("scene", parents=[common], help="the scene stored in an output file, "
                        "as TOML that reproduces the run (or the TOML of a shipped scene)")
    sc.add_argument("file", help="an output .h5 file, or the name of a shipped scene")
    sc.add_argument("-o", "--out", help="write it to this .toml file (default: print it)")
    sc.add_argument("--force", action="store_true",
                    help="replace an existing --out file if it is a stzfield scene")
    sub.add_parser("scenes", parents=[common], help="list the scenes shipped with stzfield "
                   "(run one by its name: stzfield run NAME)")
    es = sub.add_parser("estimate", parents=[common], help="estimate the time and space "
                        "error of complete runs from companion runs, stored in each file "
                        "(a file whose scene sets accuracy.target goes on refining towards it)")
    es.add_argument("files", nargs="+")
    es.add_argument("--wall-limit", type=_seconds, metavar="SECONDS",
                    help="stop (resumably: run the same command again) after this much wall time")
    es.add_argument("--quiet", action="store_true", help="print nothing but errors")
    es.add_argument("--allow-large", action="store_true",
                    help="allow companion runs (and refinements) that write more than 2 GB")
    sw = sub.add_parser("sweep", parents=[common], epilog=EPILOG,
                        help="run a scene for every combination of varied keys")
    sw.add_argument("scene", help="base scene TOML file")
    sw.add_argument("--vary", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                    required=True, help="a varied key and its values (repeatable); for a key whose "
                    "values are lists, one TOML array of them: 'loading.points=[[[0.01, 1.0]], "
                    "[[0.02, 1.0]]]'")
    sw.add_argument("--zip", action="store_true",
                    help="listed combinations (i-th values together) instead of the grid")
    sw.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a key of the base scene (repeatable)")
    sw.add_argument("--scheduler", help="address of an existing Dask scheduler")
    sw.add_argument("--workers", type=_workers, default=2, help="local Dask workers (default 2)")
    sw.add_argument("--baseline", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="the case clock advance is measured against")
    sw.add_argument("--case-wall-time", type=_seconds, metavar="SECONDS",
                    help="stop a case (resumably) after this much wall time, its set-up "
                    "included (about 1 s)")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("-o", "--out", help="output folder (default output/sweep_<scene>)")
    sw.add_argument("--force", action="store_true", help="replace case files there that hold "
                    "other runs (another base scene or stzfield version)")
    pp = sub.add_parser("paper", parents=[common],
                        help="regenerate the paper's Figs. 1, 3, 4, 5 in output/paper")
    pp.add_argument("-o", "--out", default="output/paper")
    pp.add_argument("--scheduler", help="address of an existing Dask scheduler")
    pp.add_argument("--workers", type=_workers, default=2)
    pp.add_argument("--quick", action="store_true",
                    help="fewer intensities and rates (a smoke test of the whole chain)")
    bn = sub.add_parser("bench", parents=[common],
                        help="work-precision, space convergence and cost floor")
    bn.add_argument("-o", "--out", default="output/bench")
    bn.add_argument("--quick", action="store_true",
                    help="rtol 1e-4, 1e-6, 1e-8 and N up to 256 only (a few minutes)")
    bn.add_argument("--smoke", action="store_true",
                    help="one scene, rodas4, rtol 1e-4 and 1e-6, no grid study or start-up "
                    "(seconds: that the bench runs)")
    bn.add_argument("--methods", help="comma-separated subset of the bench methods")
    bn.add_argument("--budget", type=_seconds, default=60.0, help="wall-time budget per run [s]")
    bn.add_argument("--no-space", action="store_true", help="skip the grid convergence study")
    bn.add_argument("--report-only", action="store_true",
                    help="rewrite the report and plots from OUT/results.json")
    bn.add_argument("--scenes", action="store_true",
                    help="instead: every shipped scene at its own settings over its whole run, "
                    "with its estimated error (OUT/scenes.md)")
    bn.add_argument("--preset", choices=("draft", "standard", "reference"),
                    help="with --scenes: every scene at this solver.preset's tolerance and, "
                    "with diffusion, its grid.n (OUT/scenes_PRESET.md)")
    lb = sub.add_parser("lab", parents=[common], epilog=EPILOG,
                        help="lab protocols: steady-state friction curve, velocity step, "
                        "slide-hold-slide (table and plot)")
    lb.add_argument("protocol", choices=("steady", "step", "shs"))
    lb.add_argument("scene", help="scene TOML file or shipped scene name")
    lb.add_argument("--v", type=_values, default="1e-3:3:40", metavar="A:B:N|V1,...",
                    help="steady: load-point velocities [m/s] (default 1e-3:3:40)")
    lb.add_argument("--to", type=_values, metavar="V1", help="step: the new velocity [m/s] "
                    "(default 10 × loading.v)")
    lb.add_argument("--at", type=_seconds, metavar="SECONDS",
                    help="step: time of the step (default a third of loading.duration)")
    lb.add_argument("--holds", type=_values, default="1e-3,1e-2,1e-1", metavar="A:B:N|H1,...",
                    help="shs: hold times [s] (default 1e-3,1e-2,1e-1)")
    lb.add_argument("--reshear", type=_seconds, metavar="SECONDS",
                    help="shs: sliding time before and after each hold (default loading.duration)")
    lb.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a scene key (repeatable)")
    lb.add_argument("-o", "--out", help="output folder (default output/lab_<scene>)")
    lb.add_argument("--force", action="store_true", help="replace this protocol's results there")
    st = sub.add_parser("stability", parents=[common], epilog=EPILOG,
                        help="linear stability map of steady sliding over v and k (or p), "
                        "optionally checked by simulation")
    st.add_argument("scene", help="scene TOML file or shipped scene name")
    st.add_argument("--v", type=_values, default="0.01:3:14", metavar="A:B:N|V1,...",
                    help="load-point velocities [m/s] (default 0.01:3:14)")
    axis = st.add_mutually_exclusive_group()
    axis.add_argument("--k", type=_values, metavar="A:B:N|V1,...",
                      help="loading stiffnesses [Pa/m] (default: 0.2 to 10 G/h, 10 values)")
    axis.add_argument("--p", type=_values, metavar="A:B:N|V1,...",
                      help="normal stresses [Pa] instead of stiffnesses")
    st.add_argument("--rho", type=float, help="uniform vibration intensity [-] (default: the "
                    "scene's)")
    st.add_argument("--check", action="store_true",
                    help="also run every point from its perturbed steady state (a Dask sweep) "
                    "and compare")
    st.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a scene key (repeatable)")
    st.add_argument("--workers", type=_workers, default=2, help="local Dask workers (default 2)")
    st.add_argument("--scheduler", help="address of an existing Dask scheduler")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    st.add_argument("-o", "--out", help="output folder (default output/stability_<scene>)")
    st.add_argument("--force", action="store_true", help="replace an existing report there")
    ft = sub.add_parser("fit", parents=[common], epilog=EPILOG,
                        help="fit scene keys to a measured record (least squares, "
                        "uncertainties, profiles, report)")
    ft.add_argument("record", nargs="?", help="record file (CSV or HDF5: t [s], mu [-], "
                    "optional slip_rate [m/s], sigma_mu [-]; or an event table: t_peak [s], "
                    "mu_peak [-], stress_drop [-] with sigma_t, sigma_mu), a stzfield output, "
                    "or a shipped record's name (--list)")
    ft.add_argument("--scene", help="scene to fit (file or shipped name; default: the "
                    "record's '# scene:' metadata)")
    ft.add_argument("--free", metavar="KEY,KEY,...", help="scene keys to fit")
    ft.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                    help="bounds of a free key (default: its physical range; repeatable)")
    ft.add_argument("--misfit", metavar="TERM[=W],...",
                    help="misfit terms and weights: mu, slip_rate, events (default mu, or "
                    "events for an event table)")
    ft.add_argument("--starts", type=int, default=1, help="number of starts (default 1: the "
                    "scene's values; more: Sobol points within --spread of them)")
    ft.add_argument("--spread", type=float, default=2.0, help="factor around the scene's "
                    "values for extra starts (default 2)")
    ft.add_argument("--rtol", type=float, default=1e-9, help="solver rtol of the fit's runs "
                    "(default 1e-9)")
    ft.add_argument("--sigma-log-rate", type=float, default=None,
                    help="σ_v of the slip_rate misfit term, in decades (default 0.1; an "
                    "assumption, so that term's noise level is estimated from the fit)")
    ft.add_argument("--profile-points", type=int, default=8,
                    help="points per misfit profile (default 8; 0: no profiles)")
    ft.add_argument("--no-events-first", action="store_true",
                    help="do not fit event metrics first from each start")
    ft.add_argument("--workers", type=int, default=2,
                    help="local Dask worker processes (default 2; 1: run in this process)")
    ft.add_argument("--scheduler", help="address of an existing Dask scheduler")
    ft.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a scene key (repeatable)")
    ft.add_argument("--list", action="store_true", help="list the shipped records and stop")
    ft.add_argument("--quiet", action="store_true", help="no progress lines")
    ft.add_argument("-o", "--out", help="output folder (default output/fit_<record>)")
    ft.add_argument("--force", action="store_true", help="replace an existing report there")
    sub.add_parser("keys", parents=[common],
                   help="print every scene key with default, unit and meaning")
    return ap


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        try:
            return _main(argv)
        except Exception:
            if errors.SWALLOWED:  # what broke is what C code left half done: report the signal
                raise errors.SWALLOWED.pop() from None
            raise
    except RunInterrupted as err:
        if debug:
            raise
        print(f"stzfield: {err}", file=sys.stderr)
        return err.exit_code
    except StzfieldError as err:
        if debug:
            raise
        kind = "solver failed" if err.exit_code == 3 else "error"
        print(f"stzfield: {kind}: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        if debug:
            raise
        print("stzfield: interrupted by SIGINT outside a run's integration (before it began or "
              "after it ended); every output file says how far it got (stzfield info FILE)",
              file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as err:  # a file the system refused (permissions, a folder in the way, ...)
        if debug:
            raise
        where = f"'{err.filename}': " if err.filename else ""
        print(f"stzfield: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001  a bug: one line, the traceback behind --debug
        if debug:
            raise
        print(f"stzfield: internal error: {type(err).__name__}: {err} (run again with --debug "
              "for the traceback, and please report it)", file=sys.stderr)
        return 1


def _once(specs, parse, option, hint) -> dict:
    """{key: value} of the ``option`` arguments ``specs`` (each parsed by ``parse``);
    SceneError if a key is given twice."""
    out = {}
    for spec in specs:
        key, value = parse(spec)
        if key in out:
            raise SceneError(f"{option} {key}: given twice; {hint}")
        out[key] = value
    return out


def _exit_with_parent():
    """Stop (SIGTERM, a clean interrupt) when the process that started us dies: sweeps
    run each case as a child of a Dask worker."""
    parent = os.environ.pop("STZFIELD_PARENT_PID", None)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:
        raise RunInterrupted("the process that started this run has already ended",
                             signal.SIGTERM)


def _main(argv) -> int:
    args = _parser().parse_args(argv)
    given = {a.split("=", 1)[0] for a in argv if a.startswith("--")}
    if getattr(args, "out", None) == "" and args.cmd != "run":  # (run names the file: its error)
        raise UsageError("-o '': an empty name (leave -o out for the default)")
    _refuse_repeated_sets(getattr(args, "set", None))
    if args.cmd == "keys":
        from .scene import schema_table

        print(schema_table())
        return 0
    if args.cmd == "info":
        from .output import describe

        bad = 0
        for f in args.files:  # every file gets its line; a bad one does not hide the rest
            try:
                print(describe(f))
            except StzfieldError as err:
                print(f"stzfield: error: {err}", file=sys.stderr)
                bad += 1
        return 2 if bad else 0
    if args.cmd == "scene":
        from .output import file_info, stored_scene
        from .scene import shipped_scenes

        shipped = shipped_scenes() / f"{args.file}.toml"
        if not os.path.exists(args.file) and os.path.basename(args.file) == args.file \
                and shipped.is_file():
            text = shipped.read_text(encoding="utf-8")
        else:
            info = file_info(args.file)
            stored_scene(args.file, info["scene"])  # it is a valid scene
            from .output import resume_note

            text = (f"# the scene of {args.file} (stzfield {info['attrs'].get('version', '?')}, "
                    f"status {info['status']}); run it with: stzfield run THIS.toml\n"
                    f"{resume_note(info['attrs'])}{info['scene']}")
        if args.out is None:
            print(text, end="")
            return 0
        if not args.out.endswith(".toml"):
            raise UsageError(f"--out {args.out!r}: the name must end in .toml")
        if os.path.isdir(args.out):
            raise UsageError(f"--out {args.out!r} is a folder")
        if os.path.lexists(args.out) and not args.force:  # a dangling link too
            raise UsageError(f"--out {args.out!r} exists; pass --force to replace it")
        target = os.path.realpath(args.out)  # through a symbolic link, as a plain write goes
        if os.path.exists(target):
            from .scene import load_scene

            try:
                load_scene(target)
            except SceneError as err:
                raise UsageError(f"--out {args.out!r} exists and is not a stzfield scene "
                                 f"({err}); --force replaces scene files only") from None
        folder = os.path.dirname(target)
        if not os.path.isdir(folder):
            raise UsageError(f"--out {args.out!r}: its folder does not exist")
        from .output import probe_writable

        probe_writable(folder)
        from .files import replace_file

        # through a link (target is resolved), keeping the old file's permissions
        replace_file(target, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
        print(args.out)
        return 0
    if args.cmd == "scenes":
        from .scene import load_scene, shipped_scenes

        for path in sorted(shipped_scenes().glob("*.toml")):
            first = next((ln.lstrip("# ").strip() for ln in path.read_text().splitlines()
                          if ln.startswith("#")), "")
            s = load_scene(path)
            print(f"{path.stem:30s} N = {s['grid.n']:4d}, {s['loading.duration'] * 1e3:g} ms: {first}")
        return 0
    if args.cmd == "estimate":
        import time

        from .accuracy import after_run, estimate, summary
        from .errors import AccuracyError
        from .output import file_info, stored_scene

        scenes = {}
        for f in args.files:
            info = file_info(f)
            if info["status"] != "complete":
                raise UsageError(f"'{f}': error estimates need a complete run")
            scenes[f] = stored_scene(f, info["scene"])
        end = time.monotonic() + args.wall_limit if args.wall_limit else None
        unmet = 0
        for f in args.files:  # a scene with accuracy.target goes on refining towards it
            left = None if end is None else end - time.monotonic()
            try:
                result = (after_run(f, scenes[f], wall_limit=left, allow_large=args.allow_large)
                          if scenes[f]["accuracy.target"] > 0 else
                          estimate(f, wall_limit=left, allow_large=args.allow_large))
            except AccuracyError as err:
                print(f"stzfield: {err}", file=sys.stderr)
                unmet += 1
                continue
            if not args.quiet:
                print(f)
                print(summary(result))
        return 5 if unmet else 0
    if args.cmd == "sweep":
        from .scene import load_scene, parse_set
        from .sweep import parse_vary, sweep

        scene = load_scene(args.scene, args.set)
        vary = _once(args.vary, parse_vary, "--vary", "list all its values in one --vary")
        on_top = dict(scene.overrides)
        if "output.path" in on_top:
            raise SceneError("--set output.path: a sweep names its case files itself "
                             "(OUT/cases/<case>.h5); choose the folder with -o")
        both = [k for k in vary if k in on_top]
        if both:
            raise SceneError(f"--vary {both[0]} and --set {both[0]} = {on_top[both[0]]!r}: the "
                             "varied values would replace the set one; give the key in one of "
                             "them")
        baseline = _once(args.baseline, parse_set, "--baseline", "name each varied key once")
        from .errors import AccuracyError, SweepError
        from .sweep import format_summary

        try:
            summary = sweep(scene, vary, args.out, zip_values=args.zip, scheduler=args.scheduler,
                            n_workers=args.workers, baseline=baseline or None,
                            progress=not args.quiet,
                            case_wall_time=args.case_wall_time, overwrite=args.force)
        except (SweepError, AccuracyError) as err:
            if err.summary is not None:
                print(format_summary(err.summary, list(vary)))
            raise
        print(format_summary(summary, list(vary)))
        print(summary)
        return 0
    if args.cmd == "bench":
        from .bench import METHODS, RTOLS, rewrite_report, run_bench

        if args.scenes:
            from .bench import scene_accuracy, scene_accuracy_report

            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            name = f"scenes_{args.preset}.md" if args.preset else "scenes.md"
            (out / name).write_text(scene_accuracy_report(scene_accuracy(preset=args.preset),
                                                          ["stzfield", *argv], args.preset))
            print(out / name)
            return 0
        if args.report_only:
            if not os.path.isfile(os.path.join(args.out, "results.json")):
                raise UsageError(f"--report-only: no {os.path.join(args.out, 'results.json')} "
                                 "(run stzfield bench first)")
            print(rewrite_report(args.out, ["stzfield", "bench"]))
            return 0
        methods = tuple(args.methods.split(",")) if args.methods else METHODS
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            raise UsageError(f"--methods {args.methods!r}: unknown {', '.join(unknown)}; "
                             f"choose from {', '.join(METHODS)}")
        if args.smoke:
            from .bench import bench_scenes

            print(run_bench(args.out, ("rodas4",), (1e-4, 1e-6), scenes=bench_scenes()[:1],
                            space_ns=None, budget=args.budget, startup=False,
                            argv=["stzfield", *argv]))
            return 0
        rtols = (1e-4, 1e-6, 1e-8) if args.quick else RTOLS
        ns = None if args.no_space else ((32, 64, 128, 256) if args.quick
                                         else (32, 64, 128, 256, 512, 1024, 2048))
        print(run_bench(args.out, methods, rtols, space_ns=ns, budget=args.budget,
                        argv=["stzfield", *argv]))
        return 0
    if args.cmd == "lab":
        from .lab import write_lab
        from .scene import load_scene

        for opt, kind in LAB_OPTIONS.items():
            if opt in given and kind != args.protocol:
                raise UsageError(f"{opt} does not apply to 'lab {args.protocol}' (it is an option "
                                 f"of 'lab {kind}')")
        scene = load_scene(args.scene, args.set)
        if args.to is not None and len(args.to) != 1:
            raise UsageError(f"--to: one velocity, not {len(args.to)}")
        kw = {"v": args.v, "v1": args.to[0] if args.to else 10 * scene["loading.v"],
              "t_step": args.at, "holds": args.holds, "reshear": args.reshear}
        for p in write_lab(args.protocol, scene, args.out or os.path.join(
                "output", f"lab_{scene.name}"), overwrite=args.force, **kw):
            print(p)
        return 0
    if args.cmd == "fit":
        return _fit(args, given)
    if args.cmd == "stability":
        from .scene import load_scene
        from .stability import check_map, stability_map, write_report
        from .sweep import _check_resources

        if args.rho is not None and not (math.isfinite(args.rho) and args.rho >= 0):
            raise UsageError(f"--rho {args.rho!r}: must be a finite number >= 0")
        _check_resources(args.workers, args.scheduler, None)
        if not args.check and given & {"--workers", "--scheduler"}:
            raise UsageError("--workers and --scheduler run the simulations of --check: give "
                             "--check or leave them out")
        replaced = {"loading.v": "--v"}  # scene keys the map's own options set
        if args.p:
            replaced["loading.p"] = "--p"
        else:
            replaced["loading.stiffness"] = "--k"
        if args.rho is not None:
            replaced["effects.vibration.rho"] = "--rho"
        for spec in args.set:
            key = spec.split("=", 1)[0].strip()
            if replaced.get(key):
                raise UsageError(f"--set {key}: the map sets it from {replaced[key]}; leave "
                                 "it out")
        scene = load_scene(args.scene, args.set)
        out = args.out or os.path.join("output", f"stability_{scene.name}")
        from .stability import check_report_target

        check_report_target(out, args.force)
        if args.p:
            axis, y = "p", args.p
        else:
            import numpy as np

            G_h = scene["material.G"] / scene["loading.h"]
            axis, y = "stiffness", args.k or list(np.geomspace(0.2 * G_h, 10 * G_h, 10))
        smap = stability_map(scene, args.v, y, axis=axis, rho=args.rho)
        check = None
        if args.check:
            check = check_map(smap, os.path.join(out, "check"), n_workers=args.workers,
                              scheduler=args.scheduler, progress=not args.quiet)
        for p in write_report(smap, out, check, ["stzfield", *argv], overwrite=args.force):
            print(p)
        return 0
    if args.cmd == "paper":
        from .paper import reproduce
        from .sweep import _check_resources

        _check_resources(args.workers, args.scheduler, None)
        for p in reproduce(args.out, args.scheduler, args.workers, quick=args.quick):
            print(p)
        return 0
    if args.cmd == "plot":
        from .plots import check_plot_targets, plot_compare, plot_paths, plot_run, read_plottable

        for f in args.files:  # every file is checked before any plot is written
            d = read_plottable(f)
            check_plot_targets(plot_paths(f, d["z"].size), args.force)
            late = [x for x in args.times or () if x > d["t"][-1] * (1 + 1e-9)]
            if late:
                raise UsageError(f"--times {late[0]!r}: after the last sample of '{f}' "
                                 f"(t = {d['t'][-1]:.6g} s)")
        if args.compare and not args.compare.lower().endswith(".png"):
            raise UsageError(f"--compare {args.compare!r}: the name must end in .png")
        if args.compare and not os.path.isdir(os.path.dirname(os.path.abspath(args.compare))):
            raise UsageError(f"--compare {args.compare!r}: its folder does not exist")
        from .output import probe_writable

        for folder in {os.path.dirname(os.path.abspath(f)) for f in args.files} | (
                {os.path.dirname(os.path.abspath(args.compare))} if args.compare else set()):
            probe_writable(folder)
        if args.compare:
            check_plot_targets([args.compare], args.force)
        for f in args.files:
            for p in plot_run(f, log_time=args.log_time, profile_times=args.times,
                              overwrite=args.force):
                print(p)
        if args.compare:
            print(plot_compare(args.files, args.compare, overwrite=args.force))
        return 0
    from .runner import run

    _exit_with_parent()
    if args.resume is not None and (args.scene or args.out is not None or args.force):
        raise UsageError("--resume FILE continues FILE with its stored scene: give no scene, "
                         "-o or --force with it")
    if args.resume is None:
        from .scene import load_scene

        scene = load_scene(args.scene, args.set)
    if args.plot:  # the plots' names are checked before the run, as its file is
        from .plots import check_plot_targets, plot_paths

        if args.resume is not None:
            check_plot_targets(plot_paths(args.resume), hint="remove it, or plot the run "
                               f"later with stzfield plot {args.resume} --force")
        else:
            from .runner import output_path

            check_plot_targets(plot_paths(output_path(scene, args.out), scene["grid.n"]),
                               args.force)
    if args.resume is not None:
        path = run(resume=args.resume, overrides=args.set, progress=not args.quiet,
                   allow_large=args.allow_large, wall_limit=args.wall_limit)
    else:
        path = run(scene, args.out, progress=not args.quiet, overwrite=args.force,
                   allow_large=args.allow_large, wall_limit=args.wall_limit)
    print(path)
    if args.plot:
        from .plots import plot_run

        for p in plot_run(path, overwrite=args.force):
            print(p)
    return 0


def _fit(args, given) -> int:
    import signal
    import tomllib

    from .fit import (CACHE, NAMES, SIGMA_LOG_RATE, check_options, fit, make_problem,
                      parse_terms, write_fit)
    from .lock import WriterLock
    from .output import check_result_folder
    from .records import read_record, shipped_records
    from .scene import load_scene, make_scene

    if args.list:
        for p in sorted(shipped_records().glob("*.csv")):
            rec = read_record(p)
            print(f"{p.stem}: scene {rec.meta.get('scene', '?')}; true {rec.meta.get('true', '?')}")
        return 0
    if not args.record or not args.free:
        raise UsageError("fit needs RECORD and --free KEY,... (see stzfield fit --help)")
    rec = read_record(args.record)
    if args.scene or rec.meta.get("scene"):
        scene = load_scene(args.scene or rec.meta["scene"], args.set)
    elif rec.meta.get("scene_toml"):  # a stzfield output as the record: its own scene
        scene = make_scene(tomllib.loads(rec.meta["scene_toml"]), args.set,
                           name=rec.meta.get("scene_name", "record_scene"))
    else:
        raise UsageError(f"record '{rec.path}' names no scene: give --scene")
    bounds = {}
    for spec in args.bounds:
        key, _, rng = spec.partition("=")
        lo, _, hi = rng.partition(":")
        if key.strip() in bounds:
            raise UsageError(f"--bounds {key.strip()}: given twice")
        try:
            bounds[key.strip()] = (float(lo), float(hi))
        except ValueError:
            raise UsageError(f"--bounds {spec!r}: expected KEY=LO:HI") from None
    if not 1 <= args.workers <= 256:
        raise UsageError(f"--workers {args.workers}: expected 1 to 256 (1: in this process)")
    if args.starts == 1 and "--spread" in given:
        raise UsageError("--spread spreads the starts of --starts N > 1; with one start it has "
                         "no effect")
    workers = args.workers if args.workers > 1 else 0
    check_options(args.starts, args.spread, workers, args.profile_points)
    free = [k.strip() for k in args.free.split(",") if k.strip()]
    if args.sigma_log_rate is not None and "slip_rate" not in parse_terms(args.misfit or "mu"):
        raise UsageError("--sigma-log-rate: the misfit has no slip_rate term (--misfit slip_rate)")
    sigma_v = SIGMA_LOG_RATE if args.sigma_log_rate is None else args.sigma_log_rate
    make_problem(scene, rec, free, bounds, args.misfit, args.rtol, sigma_v)  # every check
    out = args.out or os.path.join("output", f"fit_{os.path.splitext(os.path.basename(rec.path))[0]}")
    check_result_folder(out, NAMES, args.force)
    cache = os.path.join(out, CACHE)
    if os.path.isdir(cache):
        raise UsageError(f"'{cache}' is a folder; the fit keeps its runs in that file")
    got = {}

    def on_signal(signum, frame):
        got.setdefault("signum", signum)
        raise KeyboardInterrupt

    def defer(signum, frame):
        got.setdefault("signum", signum)

    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    with WriterLock(out):
        check_result_folder(out, NAMES, args.force)  # again, under the lock
        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            res = fit(scene, rec, free, bounds, args.misfit, args.starts, args.spread,
                      workers=workers, scheduler=args.scheduler, rtol=args.rtol,
                      sigma_log_rate=sigma_v,
                      profile_points=args.profile_points, cache=cache, progress=say,
                      events_first=False if args.no_events_first else "auto")
        except KeyboardInterrupt:
            signum = got.get("signum", signal.SIGINT)
            raise RunInterrupted(f"fit interrupted; the runs so far are kept in {cache}: run "
                                 "the same command again to go on from them", signum) from None
        for s in old:  # the report is written whole, even if a signal comes now
            signal.signal(s, defer)
        try:
            paths = write_fit(res, out, overwrite=args.force)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    for p in paths:
        print(p)
    if "signum" in got:
        raise RunInterrupted("interrupted after the fit was complete; its report is written",
                             got["signum"])
    return 0


def _refuse_repeated_sets(assignments):
    """UsageError if a --set key is given twice (the last would silently win)."""
    if not assignments:
        return
    from .scene import parse_set

    seen = {}
    for a in assignments:
        key = parse_set(a)[0]
        if key in seen:
            raise UsageError(f"--set {key}: given twice ({seen[key]!r} and {a!r}); give it once")
        seen[key] = a


def console():
    """Entry point of the ``stzfield`` command: ``main``, then exit; a signal that comes
    after the work is done changes nothing."""
    import signal

    from .errors import redeliver_swallowed_interrupts

    redeliver_swallowed_interrupts()
    _quiet_collector()
    from . import _cache

    _cache.FAST_BLAS_PROBE = True  # the command's own process: see _cache.load_cython_blas_alone

    def terminated(signum, frame):  # before a run takes over: a clean exit, no traceback
        raise RunInterrupted("terminated by SIGTERM outside a run's integration (before it "
                             "began or after it ended); every output file says how far it got "
                             "(stzfield info FILE)", signal.SIGTERM)

    signal.signal(signal.SIGTERM, terminated)
    inherited = _written_descriptors()
    code = main()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM):
        signal.signal(sig, signal.SIG_IGN)
    if getattr(sys.modules.get("stzfield.output"), "WRITE_FAILED", False):
        _flush_std()  # HDF5 can crash while closing a file whose writes failed: the
        os._exit(code)  # file is as safe as it gets, so skip HDF5's clean-up
    if _nothing_left_open(inherited) and _flush_std():
        import atexit

        atexit._run_exitfuncs()  # what a plain exit runs: logging, finalizers, h5py's own
        if _flush_std() and _nothing_left_open(inherited):  # nor what the handlers left
            os._exit(code)  # skips only the interpreter's teardown (see _nothing_left_open)
    sys.exit(code)  # also where the standard streams could not be written: Python says so


def _flush_std() -> bool:
    """Flush stdout and stderr, and C's stdio buffers; False if stdout or stderr could not
    be written (a full disk, a closed pipe), which the plain exit then reports as it always
    did (exit status 120)."""
    ok = True
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            ok = False
        except AttributeError:  # None: no stream to flush
            pass
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)  # what a C library printed (os._exit does not flush it)
    except (OSError, AttributeError):
        return False
    return ok


GC_AFTER = 2.0  # s of the command's process without the cyclic garbage collector


def _quiet_collector():
    """The command's first GC_AFTER seconds run without Python's cyclic garbage collector:
    start-up (numba's registries, the kernels) allocates hundreds of thousands of objects
    and frees almost none, and the collector's full passes over them took about 0.1 s of a
    0.6-0.9 s run (``benchmarks/startup.py``); a run itself leaves almost no cyclic garbage
    (0 to 20 objects per run, measured with ``gc.collect()``). A daemon timer turns the
    collector on again, and so does a fork."""
    import gc
    import threading

    if not gc.isenabled() or not _own_process():
        return
    gc.disable()
    os.register_at_fork(after_in_child=gc.enable)
    timer = threading.Timer(GC_AFTER, gc.enable)
    timer.daemon = True
    timer.start()


def _own_process() -> bool:
    """Whether this process is the command's (``stzfield`` or ``python -m stzfield``), not
    another program that called ``console()`` (a notebook kernel), which goes on after it."""
    try:
        arg0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
        return arg0.name == "stzfield" or arg0 == Path(__file__).with_name("__main__.py")
    except Exception:
        return False


def _written_descriptors():
    """The file descriptors (with their inodes) that this process holds open for writing, or
    None where the system does not list them (then the plain exit is taken). 0-2 count too:
    with a standard stream closed at the start, a file opened later takes its number."""
    import fcntl

    for folder in ("/proc/self/fd", "/dev/fd"):
        try:
            fds = [int(name) for name in os.listdir(folder)]
        except (OSError, ValueError):
            continue
        out = set()
        for fd in fds:
            try:
                if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE != os.O_RDONLY:
                    out.add((fd, os.fstat(fd).st_ino))
            except OSError:  # the listing's own descriptor, closed by now
                pass
        return out
    return None


def _nothing_left_open(inherited) -> bool:
    """True when the command's process may end without the interpreter's teardown: it is
    the command's own (``stzfield`` or ``python -m stzfield``, not a program that called
    ``console()``); it holds no file descriptor open for writing that it did not inherit
    (``inherited``, from ``_written_descriptors``): no HDF5 file, no Python file and no file
    of a C library, whose buffers the teardown would flush; no thread runs but the main one
    and daemons; no profiler, tracer or interactive prompt waits for the end. The teardown
    then only frees memory, and with numba's and LLVM's objects loaded that takes about
    0.1-0.45 s, up to a third of a whole short run (measured by
    ``benchmarks/startup.py``). Any doubt (an error while looking) is a False: the plain
    exit is always right. Not seen: a Python buffered writer around a descriptor the
    process inherited (``os.fdopen(3, "w")``); the command makes none."""
    import atexit
    import threading

    try:
        if inherited is None or not hasattr(atexit, "_run_exitfuncs") or not _own_process():
            return False
        if (sys.flags.inspect or os.environ.get("PYTHONINSPECT") or sys.getprofile()
                or sys.gettrace()):
            return False  # python -i; a profiler (cProfile writes its file at the plain exit)
        if any(t is not threading.main_thread() and not t.daemon and t.is_alive()
               for t in threading.enumerate()):
            return False
        now = _written_descriptors()
        return now is not None and now <= inherited
    except Exception:
        return False


if __name__ == "__main__":
    console()
