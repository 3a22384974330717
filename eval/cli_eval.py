"""`vio eval RUN [--gt GT]`: evaluate a run directory against ground truth and write
RUN/eval.json (ate_rmse_m, ate_alignment, rpe, error_vs_speed {slope_s, intercept_m, r2}, plus
ATE under every alignment, association counts and the td report) and PNG figures next to it:
trajectory.png (top view), error_over_time.png, error_vs_speed.png, td_over_time.png and,
when the sequence has cam0/exposure.csv, td_vs_exposure.png.

--gt defaults to the "sequence" recorded in RUN/summary.json. It is one of: a sequence folder
(its ground truth plus the frame stamps and exposure times the td report uses); a folder that
holds only EuRoC ground truth (mav0/state_groundtruth_estimate0/data.csv, given as that mav0's
parent, mav0, or state_groundtruth_estimate0 itself; no imu0/cam0 or sensor.yaml needed); or a
ground-truth file of any name, told apart by its content: EuRoC data.csv (comma-separated, ns
stamps, q_w first, as `evo_ape euroc` reads) or TUM (seconds, q_w last, as `evo_ape tum`).
The estimate is associated with the ground truth by interpolating the ground truth at the
estimate's own stamps (IMU clock); stamps outside the ground-truth span are not used and are
counted, never extrapolated.
This module only reads files, calls the metrics core and writes results; no maths here.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.errors import SequenceError, VioError
from vio.datasets.jsonout import jsonable
from vio.eval import metrics as M
from vio.eval.tdreport import td_report
from vio.eval.tum import read_tum


RECORDING_SUFFIXES = (".bag", ".mcap", ".db3")


@dataclass
class Reference:
    gt: M.Poses
    source: str
    frame_t_ns: np.ndarray | None = None
    exposure_ns: np.ndarray | None = None


def _io():
    try:
        from vio.datasets import io
    except ImportError:
        raise VioError("reading a sequence folder or EuRoC ground truth needs vio.datasets.io, which is not "
                       "available in this build; pass --gt with a TUM ground-truth file instead") from None
    return io


def _load_sequence(path: Path):
    return _io().load_sequence(path)


def _is_euroc_csv(path: Path) -> bool:
    """EuRoC ground truth (commas, integer ns stamps, q_w first) rather than TUM (seconds, q_w
    last): said by an EuRoC header when there is one, else by the first data row."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            s = line.strip()
            if "p_RS_R" in s or "q_RS_w" in s:
                return True
            if s and s[0] in "0123456789+-.":
                return "," in s and s.split(",")[0].strip().isdigit()
    return False


def _read_gt_file(path: Path) -> M.Poses:
    try:
        if _is_euroc_csv(path):
            return M.poses_from_groundtruth(_io().load_groundtruth_csv(path))
        return read_tum(path)
    except UnicodeDecodeError:
        raise SequenceError(path, None, "is not text (binary or corrupt file?); expected EuRoC or TUM ground truth") from None


def _gt_only_file(folder: Path) -> Path | None:
    """The ground-truth file of a folder that is not a sequence (no imu0/ or cam0/) but holds
    EuRoC ground truth: a mav0 folder, its parent, or state_groundtruth_estimate0 itself."""
    if any((d / s).is_dir() for d in (folder, folder / "mav0") for s in ("imu0", "cam0")):
        return None
    gt_csv = Path("state_groundtruth_estimate0", "data.csv")
    return next((p for p in (folder / "mav0" / gt_csv, folder / gt_csv, folder / "data.csv") if p.is_file()), None)


def load_reference(gt: str | Path) -> Reference:
    """A ground-truth file (EuRoC csv or TUM), a folder of EuRoC ground truth only, or a sequence
    folder (ground truth + frame stamps and exposure times)."""
    gt = Path(gt)
    if gt.is_file() and gt.suffix.lower() in RECORDING_SUFFIXES:
        raise VioError(f"{gt} is a recording, which carries no EuRoC ground truth; pass --gt with a sequence "
                       f"folder (e.g. from `vio convert`), a EuRoC ground-truth data.csv or a TUM file")
    if gt.is_file():
        return Reference(_read_gt_file(gt), str(gt))
    if not gt.is_dir():
        raise VioError(f"{gt}: ground truth not found (neither a folder nor a EuRoC/TUM ground-truth file)")
    only = _gt_only_file(gt)
    if only is not None:
        return Reference(_read_gt_file(only), str(gt))
    seq = _load_sequence(gt)
    if seq.gt is None or len(seq.gt) == 0:
        raise VioError(f"{gt}: the sequence has no ground truth (mav0/state_groundtruth_estimate0/data.csv)")
    ex = getattr(seq.frames, "exposure_ns", None)
    return Reference(M.poses_from_groundtruth(seq.gt), str(gt), np.asarray(seq.frames.t_ns), None if ex is None else np.asarray(ex))


def read_summary(run_dir: Path) -> dict:
    p = run_dir / "summary.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise VioError(f"{p}: not valid JSON ({err})") from None


def resolve_gt(run_dir: Path, gt, summary: dict) -> Path:
    if gt is not None:
        return Path(gt)
    seq = summary.get("sequence")
    if not seq:
        raise VioError(f"{run_dir}: summary.json names no sequence; pass --gt SEQ")
    p = Path(seq)
    if not p.is_absolute() and not p.exists() and (run_dir / p).exists():
        p = run_dir / p
    return p


def evaluate_run(run_dir, gt=None, *, alignment: str = "se3", rpe_lengths_m=None, segment_s: float = 2.0,
                 max_gap_s: float = 0.1, plots: bool = True, reference: Reference | None = None) -> dict:
    """Evaluate RUN (trajectory.tum, td.csv, summary.json) and write RUN/eval.json (+ PNGs).
    Returns the eval.json content; the Evaluation object is under the key '_evaluation'
    of the returned dict only (not written) so callers can draw overlays."""
    run_dir = Path(run_dir)
    traj = run_dir / "trajectory.tum"
    if not traj.is_file():
        raise VioError(f"{run_dir}: no trajectory.tum (is this a run directory written by `vio run`?)")
    summary = read_summary(run_dir)
    ref = reference or load_reference(resolve_gt(run_dir, gt, summary))
    est = read_tum(traj)
    ev = M.evaluate(est, ref.gt, alignment=alignment, rpe_lengths_m=rpe_lengths_m, segment_s=segment_s, max_gap_s=max_gap_s)
    out = ev.to_dict()
    out["run"] = str(run_dir)
    out["ground_truth"] = ref.source
    td = td_report(run_dir, ref.frame_t_ns, ref.exposure_ns, plots=plots)
    if td is not None:
        out["td"] = td
    keep = ("td_mode", "models", "td_final_s", "td_sigma_s", "frames", "duration_s", "wall_time_s", "realtime_factor", "counters")
    out["summary"] = {k: summary[k] for k in keep if k in summary}
    if plots:
        from vio.eval import plots as P
        rep = ev.ate[alignment]
        figs = out.setdefault("figures", [])
        P.plot_trajectory_top(ev.assoc.gt.p, [(f"estimate ({alignment.upper()}-aligned)", rep.est_aligned.p)],
                              run_dir / "trajectory.png", title=f"Trajectory vs ground truth (top view), ATE {out['ate_rmse_m'] * 1e3:.1f} mm")
        P.plot_error_over_time(ev.assoc.est.t_s, rep.trans_err_m, run_dir / "error_over_time.png",
                               title=f"Position error over time ({alignment.upper()}-aligned)", rmse_m=out["ate_rmse_m"])
        P.plot_error_vs_speed(ev.segments.speed_mps, ev.segments.error_m, ev.error_vs_speed, run_dir / "error_vs_speed.png",
                              title=f"Error vs speed ({segment_s:g} s segments, {alignment.upper()}-aligned)")
        figs += ["trajectory.png", "error_over_time.png", "error_vs_speed.png"] + (td or {}).get("figures", [])
    out = jsonable(out)
    (run_dir / "eval.json").write_text(json.dumps(out, indent=2) + "\n")
    out["_evaluation"] = ev
    return out


def _ms(x):
    return "-" if x is None else f"{x * 1e3:.2f}"


def format_report(d: dict) -> str:
    a = d["association"]
    evs = d["error_vs_speed"]
    lines = [f"run {d['run']}  vs  ground truth {d['ground_truth']}",
             f"  poses used {a['n_used']} of {a['n_estimate']} ({a['n_outside_gt_span']} outside the ground-truth span, "
             f"{a['n_in_gt_gap']} in ground-truth gaps); path {d['path_length_m']:.1f} m, {d['duration_s']:.1f} s, "
             f"mean speed {d['speed_mean_mps']:.2f} m/s",
             f"  ATE RMSE  {d['ate_rmse_m'] * 1e3:8.2f} mm  (reported: {d['ate_alignment'].upper()})   "
             f"SE3 {_ms(d.get('ate_se3_rmse_m'))} mm   4-DoF {_ms(d.get('ate_4dof_rmse_m'))} mm   Sim3 {_ms(d.get('ate_sim3_rmse_m'))} mm"]
    rpe = d["rpe"]
    for key, r in rpe["per_length"].items():
        if r.get("n"):
            lines.append(f"  RPE {r['length_m']:7.2f} m  trans {r['trans_mean_m'] * 1e3:8.2f} mm ({r['trans_pct_mean']:.2f} %)  "
                         f"rot {r['rot_mean_deg']:.3f} deg  n={r['n']}")
        else:
            lines.append(f"  RPE {r['length_m']:7.2f} m  no sub-trajectory of that length")
    if evs.get("slope_s") is not None:
        lines.append(f"  error vs speed: e = {evs['slope_s'] * 1e3:.2f} ms * v + {evs['intercept_m'] * 1e3:.2f} mm  "
                     f"(r2 {evs['r2']:.3f}, {evs['n_segments']} segments of {evs['segment_s']:g} s)")
    else:
        lines.append(f"  error vs speed: no fit ({evs.get('reason')})")
    lag = d.get("pose_lag") or {}
    if lag.get("lag_s") is not None:
        lines.append(f"  apparent pose lag {lag['lag_s'] * 1e3:+.2f} ms (estimate(t) ~ truth(t - lag); ATE at that lag "
                     f"{lag['rmse_at_lag_m'] * 1e3:.2f} mm)")
    td = d.get("td")
    if td:
        lines.append(f"  {td['words']}; held {td['held_fraction'] * 100:.0f} % of frames")
        vx = td.get("vs_exposure")
        if vx and vx.get("slope") is not None:
            lines.append(f"  td vs exposure: slope {vx['slope']:+.3f} (ms per ms), rho {vx['rho']:+.2f}, n={vx['n']}")
    if d.get("figures"):
        lines.append(f"  figures: {', '.join(d['figures'])}")
    return "\n".join(lines)


def _floats(s: str | None):
    if not s:
        return None
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise VioError(f"expected a comma-separated list of numbers, got {s!r}") from None


def add_arguments(p) -> None:
    p.add_argument("run", help="run directory written by `vio run` (trajectory.tum, td.csv, summary.json)")
    p.add_argument("--gt", default=None, help="ground truth: a sequence folder, a folder with only "
                   "mav0/state_groundtruth_estimate0/data.csv, or a file (EuRoC data.csv or TUM, told apart by "
                   "content) (default: the sequence named in RUN/summary.json)")
    p.add_argument("--align", default="se3", choices=M.ALIGNMENTS,
                   help="alignment reported as ate_rmse_m (all are computed and stored); default se3")
    p.add_argument("--rpe-lengths", default=None, metavar="M,M,...",
                   help="RPE sub-trajectory lengths in metres (default 10,20,30,40,50 m, or 10..50 %% of the "
                        "length when the trajectory is shorter than 100 m)")
    p.add_argument("--segment-s", type=float, default=2.0, help="segment duration for error vs speed [s] (default 2)")
    p.add_argument("--max-gap-s", type=float, default=0.1,
                   help="do not interpolate ground truth across gaps longer than this [s] (default 0.1)")
    p.add_argument("--no-plots", action="store_true", help="write eval.json only")


def main(args) -> int:
    d = evaluate_run(args.run, args.gt, alignment=args.align, rpe_lengths_m=_floats(args.rpe_lengths),
                     segment_s=args.segment_s, max_gap_s=args.max_gap_s, plots=not args.no_plots)
    print(format_report(d))
    print(f"wrote {Path(args.run) / 'eval.json'}")
    return 0
