"""The ``vio`` command line. It only parses arguments and dispatches to the module that
owns each subcommand; every module exposes ``add_arguments(parser)`` and ``main(args)``.
Errors the user can act on (VioError) are printed as one sentence, never a traceback."""
from __future__ import annotations

import argparse
import importlib
import signal
import sys

# subcommand -> (module, one-line help). Only the module of the subcommand run is imported.
COMMANDS = {
    "simulate": ("vio.datasets.sim.cli", "simulate a sequence folder with injectable timing effects"),
    "run": ("vio.run", "run VIO on a sequence folder, ROS bag or MCAP"),
    "eval": ("vio.eval.cli_eval", "evaluate a run against ground truth (ATE, RPE, error vs speed)"),
    "compare": ("vio.eval.compare", "run a sequence with td fixed and online and compare"),
    "sweep": ("vio.eval.sweep", "many runs over a grid, aggregated (fleet regression)"),
    "diagnose": ("vio.eval.diagnose", "which effect a run's model is missing (RUN), or what a sequence's inputs show (SEQ)"),
    "bound": ("vio.eval.td_bound", "how well a recording with ground truth can pin td at all (Cramer-Rao bound), and how much of it a run keeps"),
    "report": ("vio.eval.report", "one self-contained page of a run: RUN/report.html (findings, fixes, figures)"),
    "calib-td": ("vio.calib.cli", "offline td by gyro/camera rotation-rate cross-correlation"),
    "convert": ("vio.datasets.convert", "convert a ROS1/ROS2 bag or MCAP into a sequence folder"),
    "demo": ("vio.demo", "simulate -> run -> eval -> diagnose on a built-in default"),
}

TD_CONVENTION = "Sign convention: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms)."


def build_parser(argv: list[str] | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser and the subcommand modules. With argv, only the module of the subcommand
    argv names is imported (the others are listed by their help line): importing all ten
    cost ~1.5 CPU-s per `vio run`, 5 % of a 30 s sequence's run. Without argv, all of them."""
    parser = argparse.ArgumentParser(prog="vio", description="Visual-inertial odometry that estimates the camera-IMU time offset td online. " + TD_CONVENTION)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    wanted = None
    if argv is not None:
        wanted = next((a for a in argv if not a.startswith("-")), None)
    for name, (modname, help_) in COMMANDS.items():
        if wanted is not None and name != wanted:
            sub.add_parser(name, help=help_)
            modules[name] = None
            continue
        try:
            mod = importlib.import_module(modname)
        except ImportError as exc:  # a subcommand whose module is missing stays listed
            if exc.name and not modname.startswith(exc.name):
                raise
            p = sub.add_parser(name, help=help_ + " [not available]")
            modules[name] = None
            continue
        p = sub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip() + "\n\n" + TD_CONVENTION,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        modules[name] = mod
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    from vio.errors import VioError

    argv = sys.argv[1:] if argv is None else list(argv)
    parser, modules = build_parser(argv)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 1
    mod = modules[args.command]

    def _terminate(signum, frame):
        # SIGTERM (a job scheduler, `kill`) ends a run like Ctrl-C: outputs kept, partial
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    if mod is None:
        print(f"vio {args.command}: not available in this build", file=sys.stderr)
        return 1
    try:
        if getattr(mod, "NEEDS_RUNNER", False):
            # evaluation (compare, sweep, diagnose) sits above the estimator and never imports
            # it: the command line, the top floor, hands it the runner
            import vio.pipeline
            rc = mod.main(args, run_sequence=vio.pipeline.run_sequence)
        else:
            rc = mod.main(args)
    except VioError as err:
        print(f"vio {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        out = getattr(args, "out", None)
        where = (f"; what was done is in {out} (summary.json says complete: false)"
                 if args.command == "run" and out else "")
        print(f"vio {args.command}: interrupted{where}", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
