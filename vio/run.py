"""Run visual-inertial odometry on a sequence folder (EuRoC layout + tracks.csv), a ROS1 bag,
a ROS2 bag folder or an MCAP file, with td fixed or estimated online, and write the run
directory: trajectory.tum, td.csv, summary.json, residuals.npz (+ vio.mcap for Foxglove).

Examples:
  vio run SEQ --out RUN                         # td estimated online from td_init = 0
  vio run SEQ --out RUN --td fixed --td-init-ms -12
  vio run SEQ --out RUN --td-init calib         # initialise from `vio calib-td`
  vio run SEQ --out RUN --model exposure        # add the exposure-coupled stamp model

When the run fails (cannot initialise, diverged, ...), the error also says what the input-side
checks of `vio diagnose SEQ` find (IMU burst stamping, frame-counter drops, a still or moving
start, effects this motion cannot test) and the `vio run ... --model NAME` to try.
"""
from __future__ import annotations

import json
import sys

from vio.errors import VioError
from vio.datasets.timefmt import td_words

from .pipeline import MODEL_NAMES as MODELS


def theta_lines(summary: dict, prefix: str = "  ") -> list[str]:
    """The estimated effect parameters of a run summary, one line each (td excluded)."""
    return [f"{prefix}{name}: {th['value']:.6g} ± {th['sigma']:.2g}"
            for name, th in summary.get("theta", {}).items() if name != "td"]


RECORDING_OPTIONS = ("calib", "imu_calib", "imu_topic", "image_topic")
# the options of a failed run that the suggested command repeats (flag, attribute)
REPEATED_OPTIONS = (("--config", "config"), ("--td", "td"), ("--td-init-ms", "td_init_ms"),
                    ("--td-init", "td_init"), ("--frontend", "frontend"), ("--window", "window"),
                    ("--calib", "calib"), ("--imu-calib", "imu_calib"), ("--imu-topic", "imu_topic"),
                    ("--image-topic", "image_topic"))


def with_input_hint(err: VioError, args, cfg: dict, recording: dict) -> VioError:
    """The run's error (cannot initialise, diverged, ...) followed by what the input-side
    checks of `vio diagnose SEQ` (vio.eval.diagnose_seq) find: the effects present in the
    input with the `vio run ... --model NAME` to try, the start (still or in motion) and the
    effects this motion cannot test. The original error, unchanged, if the diagnosis fails."""
    try:
        from vio.eval.diagnose_seq import diagnose_sequence, failure_hint
        extra = []
        for flag, attr in REPEATED_OPTIONS:
            v = getattr(args, attr, None)
            if v is not None:
                extra += [flag, v]
        d = diagnose_sequence(args.source, config=cfg, run_dir=args.out, models=args.model or [],
                              extra_args=extra, recording=recording)
        first, *rest = failure_hint(d, args.source).split("\n")
    except Exception:       # the hint must never hide the run's own error
        return err
    return VioError("; ".join([str(err).rstrip("."), first]) + "".join(f"\n  {r}" for r in rest))


def add_arguments(p):
    p.add_argument("source", help="sequence folder, ROS1 .bag, ROS2 bag folder or .mcap")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--config", help="YAML overlaid on configs/default.yaml")
    p.add_argument("--td", choices=("fixed", "online"), help="td fixed at --td-init-ms, or estimated online (default: config, online)")
    p.add_argument("--td-init-ms", help="initial td [ms] (t_imu = t_cam + td; camera 12 ms late = -12), or 'calib' to take it from `vio calib-td`")
    p.add_argument("--td-init", choices=("calib",), help="same as --td-init-ms calib")
    p.add_argument("--model", action="append", default=[], choices=MODELS, metavar="NAME",
                   help="add an effect model (repeatable): " + ", ".join(MODELS))
    p.add_argument("--frontend", choices=("tracks", "klt"), help="use cam0/tracks.csv (default when present) or track the images with KLT")
    p.add_argument("--write-tracks", action="store_true", help="with --frontend klt: write the tracks it produced to RUN/tracks.csv")
    p.add_argument("--debug-frames", type=int, default=0, metavar="N", help="with --frontend klt: write every Nth frame with tracks and velocities as PNG in RUN/debug/")
    p.add_argument("--window", type=int, help="sliding-window length [keyframes]")
    p.add_argument("--no-mcap", action="store_true", help="do not write RUN/vio.mcap")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    try:
        from vio.datasets.rosbag import add_recording_arguments
        add_recording_arguments(p)
    except ImportError:
        pass


def main(args) -> int:
    from vio.configs.loader import load_config
    from .pipeline import run_sequence

    cfg = load_config(args.config)
    if args.no_mcap:
        cfg["output"]["mcap"] = False
    if args.window:
        cfg["window"]["size"] = int(args.window)
    td_init = args.td_init_ms
    if args.td_init == "calib":
        td_init = "calib"
    if td_init is not None and td_init != "calib":
        try:
            td_init = float(td_init)
        except ValueError:
            raise VioError(f"--td-init-ms must be a number of milliseconds or 'calib', not {td_init!r}") from None
    recording = {k: getattr(args, k, None) for k in RECORDING_OPTIONS}
    try:
        summary = run_sequence(args.source, args.out, config=cfg, progress=not args.no_progress,
                               td_mode=args.td, td_init_ms=td_init, models=args.model or None,
                               frontend=args.frontend, recording=recording,
                               write_tracks=args.write_tracks, debug_frames=args.debug_frames)
    except VioError as err:
        raise with_input_hint(err, args, cfg, recording) from err
    print(f"run written to {args.out}")
    print(f"  td mode {summary['td_mode']}, models {summary['models'] or 'none'}")
    print(f"  final {td_words(summary['td_final_s'], summary['td_sigma_s'])}")
    for line in theta_lines(summary):
        print(line)
    st = summary["status_counts"]
    print(f"  frames {summary['frames']} (estimating {st['estimating']}, held {st['held']}, fixed {st['fixed']}), "
          f"{summary['duration_s']:.1f} s of data in {summary['wall_time_s']:.1f} s "
          f"(realtime factor {summary['realtime_factor']:.2f})")
    bad = {k: v for k, v in summary["counters"].items() if ":" in k and v
           and not (k.endswith("missing_images") and summary.get("frontend") == "tracks")}
    if bad:
        print("  inputs repaired or rejected: " + json.dumps(bad))
    return 0
