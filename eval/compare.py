"""`vio compare SEQ [--td-init-ms X] [--out DIR]`: run the same sequence twice through
vio.pipeline.run_sequence, once with td FIXED at the initial value and once with td estimated
ONLINE, evaluate both against the ground truth, print one table (ATE, RPE, td final +- sigma in
words, error-vs-speed slope and intercept, wall time) and write DIR/compare.json and the
overlay figure DIR/compare.png (both trajectories vs ground truth; td over time of both).
Runs go to DIR/fixed and DIR/online (each a full run directory with its own eval.json).

Sign convention: t_imu = t_cam + td; td = -12 ms means the camera stamps are 12 ms late.
This module orchestrates and prints; the metrics are vio.eval.metrics, the estimator is vio.
"""
from __future__ import annotations

import json
from pathlib import Path

from vio.errors import VioError
from vio.datasets.jsonout import jsonable
from vio.eval.cli_eval import evaluate_run, load_reference
from vio.eval.tdreport import read_td_csv, td_words

MODES = ("fixed", "online")


def read_truth(seq) -> dict | None:
    """The simulator's <SEQ>.truth.json next to the folder, when there is one."""
    p = Path(seq)
    tp = p.parent / (p.name + ".truth.json")
    if tp.is_file():
        try:
            return json.loads(tp.read_text())
        except json.JSONDecodeError:
            return None
    return None


def models_for(mode: str, models) -> list | None:
    """The fixed run must not carry the time_offset model (that would make td online)."""
    if models is None:
        return None
    ms = [m for m in models if not (mode == "fixed" and m == "time_offset")]
    return ms


def row_from_eval(mode: str, summary: dict, ev: dict) -> dict:
    """The numbers of one table column (also a compare.json / results.jsonl record)."""
    rpe = ev.get("rpe", {})
    per = [r for r in rpe.get("per_length", {}).values() if r.get("n")]
    first = per[0] if per else {}
    evs = ev.get("error_vs_speed", {})
    td = ev.get("td") or {}
    td_final = summary.get("td_final_s", td.get("td_final_s"))
    td_sigma = summary.get("td_sigma_s", td.get("td_sigma_final_s"))
    return {
        "mode": mode, "td_mode": summary.get("td_mode", mode),
        "ate_rmse_m": ev.get("ate_rmse_m"), "ate_alignment": ev.get("ate_alignment"),
        "ate_mean_m": ev.get("ate_mean_m"), "ate_4dof_rmse_m": ev.get("ate_4dof_rmse_m"),
        "rpe_first_length_m": first.get("length_m"), "rpe_first_trans_mean_m": first.get("trans_mean_m"),
        "rpe_first_rot_mean_deg": first.get("rot_mean_deg"),
        "rpe_trans_pct_mean": rpe.get("trans_pct_mean"), "rpe_rot_deg_per_m_mean": rpe.get("rot_deg_per_m_mean"),
        "td_final_s": td_final, "td_sigma_s": td_sigma,
        "td_words": td_words(td_final, td_sigma) if td_final is not None else "td unknown",
        "held_fraction": td.get("held_fraction"),
        "evs_slope_s": evs.get("slope_s"), "evs_intercept_m": evs.get("intercept_m"), "evs_r2": evs.get("r2"),
        "pose_lag_s": (ev.get("pose_lag") or {}).get("lag_s"),
        "speed_mean_mps": ev.get("speed_mean_mps"), "path_length_m": ev.get("path_length_m"),
        "wall_time_s": summary.get("wall_time_s"), "realtime_factor": summary.get("realtime_factor"),
        "frames": summary.get("frames"),
    }


def _f(x, scale=1.0, fmt="{:.2f}", signed=False):
    if x is None:
        return "-"
    s = fmt.format(x * scale)
    return ("+" + s) if signed and x * scale >= 0 and not s.startswith("+") else s


def format_table(rows: dict, title: str, td_true_s=None) -> str:
    """One table, a column per mode."""
    modes = list(rows)
    spec = [
        ("ATE RMSE [mm] ({})".format((rows[modes[0]].get("ate_alignment") or "se3").upper()), lambda r: _f(r["ate_rmse_m"], 1e3)),
        ("ATE RMSE 4-DoF [mm]", lambda r: _f(r["ate_4dof_rmse_m"], 1e3)),
        ("ATE mean [mm]", lambda r: _f(r["ate_mean_m"], 1e3)),
        (f"RPE trans @ {_f(rows[modes[0]]['rpe_first_length_m'], 1, '{:g}')} m [mm]", lambda r: _f(r["rpe_first_trans_mean_m"], 1e3)),
        (f"RPE rot @ {_f(rows[modes[0]]['rpe_first_length_m'], 1, '{:g}')} m [deg]", lambda r: _f(r["rpe_first_rot_mean_deg"], 1, "{:.3f}")),
        ("RPE trans, all lengths [%]", lambda r: _f(r["rpe_trans_pct_mean"], 1, "{:.3f}")),
        ("td final +- sigma [ms]", lambda r: (_f(r["td_final_s"], 1e3, signed=True) + " +- " + _f(r["td_sigma_s"], 1e3))),
        ("error vs speed: slope [ms]", lambda r: _f(r["evs_slope_s"], 1e3)),
        ("error vs speed: intercept [mm]", lambda r: _f(r["evs_intercept_m"], 1e3)),
        ("error vs speed: r2", lambda r: _f(r["evs_r2"], 1, "{:.3f}")),
        ("apparent pose lag [ms]", lambda r: _f(r["pose_lag_s"], 1e3, signed=True)),
        ("wall time [s]", lambda r: _f(r["wall_time_s"], 1, "{:.1f}")),
        ("realtime factor [x]", lambda r: _f(r["realtime_factor"], 1, "{:.2f}")),
    ]
    w0 = max(len(s[0]) for s in spec) + 2
    cells = {m: [fn(rows[m]) for _, fn in spec] for m in modes}
    w = max(18, *(len(c) for m in modes for c in cells[m])) + 2
    head = f"{'':{w0}}" + "".join(f"{('td ' + m):>{w}}" for m in modes)
    lines = [title, head, "-" * len(head)]
    for k, (name, _) in enumerate(spec):
        lines.append(f"{name:{w0}}" + "".join(f"{cells[m][k]:>{w}}" for m in modes))
    lines.append("-" * len(head))
    for m in modes:
        lines.append(f"td {m:7s} {rows[m]['td_words']}")
    if td_true_s is not None:
        lines.append(f"injected  {td_words(td_true_s)}")
    lines.append("Sign convention: t_imu = t_cam + td; a negative td means the camera stamps are late.")
    lines.append("Apparent pose lag: the shift that best explains the error, estimate(t) ~ truth(t - lag); > 0 = poses late.")
    return "\n".join(lines)


def compare(seq, out_dir, *, td_init_ms: float = 0.0, config=None, gt=None, models=None, alignment: str = "se3",
            segment_s: float = 2.0, run_fn=None, plots: bool = True) -> dict:
    """Run fixed and online, evaluate both, write compare.json (+ compare.png); returns it
    with the printed table under 'table'."""
    if config is not None:               # refused before the first run, not after it
        from vio.configs.loader import load_config
        load_config(config)
    if run_fn is None:
        raise VioError("compare needs the estimator's runner: pass run_fn=vio.pipeline.run_sequence")
    seq, out_dir = Path(seq), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ref = load_reference(gt or seq)
    truth = read_truth(seq) or {}
    td_true = truth.get("td_true_s")
    rows, evals, series = {}, {}, []
    for mode in MODES:
        run_dir = out_dir / mode
        kw = {"td_mode": mode, "td_init_ms": float(td_init_ms)}
        ms = models_for(mode, models)
        if ms is not None:
            kw["models"] = ms
        summary = run_fn(str(seq), str(run_dir), config=config, **kw) or {}
        if summary.get("td_mode") not in (None, mode):
            raise VioError(f"asked for td {mode} but the run reports td_mode={summary.get('td_mode')!r}")
        ev = evaluate_run(run_dir, alignment=alignment, segment_s=segment_s, plots=plots, reference=ref)
        evals[mode] = ev.pop("_evaluation")
        rows[mode] = row_from_eval(mode, summary, ev)
        rows[mode]["run_dir"] = str(run_dir)
        if (run_dir / "td.csv").is_file():
            series.append((f"td {mode}", read_td_csv(run_dir / "td.csv")))
    title = (f"vio compare {seq}  (td fixed at {td_init_ms:+.2f} ms vs online from {td_init_ms:+.2f} ms; "
             f"ATE {alignment.upper()}-aligned)")
    table = format_table(rows, title, td_true)
    out = {"sequence": str(seq), "ground_truth": ref.source, "td_init_ms": float(td_init_ms), "alignment": alignment,
           "td_true_s": td_true, "modes": rows, "table": table}
    if plots:
        from vio.eval import plots as P
        curves = [(f"td {m} (ATE {rows[m]['ate_rmse_m'] * 1e3:.1f} mm)", evals[m].ate[alignment].est_aligned.p) for m in MODES]
        gt_p = evals[MODES[0]].assoc.gt.p
        P.plot_compare(gt_p, curves, series, out_dir / "compare.png",
                       title=f"{seq.name}: td fixed at {td_init_ms:+.1f} ms vs online", td_true_s=td_true)
        out["figure"] = "compare.png"
    out = jsonable(out)
    (out_dir / "compare.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


def add_arguments(p) -> None:
    p.add_argument("seq", help="sequence folder (EuRoC layout with ground truth)")
    p.add_argument("--td-init-ms", type=float, default=0.0,
                   help="td of the fixed run and initial td of the online run [ms] (default 0)")
    p.add_argument("--out", default=None, help="output folder (default: compare_<SEQ name>)")
    p.add_argument("--gt", default=None, help="ground truth (sequence folder or TUM file; default SEQ)")
    p.add_argument("--config", default=None, help="estimator config YAML (default: the built-in one)")
    p.add_argument("--model", dest="models", action="append", default=None, metavar="NAME",
                   help="extra effect model for both runs (repeatable; time_offset is dropped from the fixed run)")
    p.add_argument("--align", default="se3", choices=("se3", "4dof", "sim3"), help="reported ATE alignment (default se3)")
    p.add_argument("--segment-s", type=float, default=2.0, help="segment duration for error vs speed [s]")


NEEDS_RUNNER = True      # vio.cli passes run_sequence


def main(args, run_sequence=None) -> int:
    seq = Path(args.seq)
    if not seq.exists():
        raise VioError(f"{seq}: no such sequence")
    out = Path(args.out) if args.out else Path(f"compare_{seq.resolve().name}")
    res = compare(seq, out, td_init_ms=args.td_init_ms, config=args.config, gt=args.gt, models=args.models,
                  alignment=args.align, segment_s=args.segment_s, run_fn=run_sequence)
    print(res["table"])
    print(f"wrote {out / 'compare.json'} and {out / 'compare.png'}")
    return 0
