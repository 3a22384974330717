"""Benchmark of the missing-effect loop (printed, not run by pytest) on simulated sequences
with hidden effects: every effect of shared/FORMATS.md alone, two combinations, a clean
control, and sequences with weak excitation or no still start. For each, the loop a user runs:

    vio run SEQ --td fixed --td-init-ms 0      # round 0: the user's first model
    vio diagnose RUN                          # sequential probes, verdict per effect
    run the top missing finding's fix command, diagnose that run, ... (at most 4 rounds)

and it prints, per sequence, the effects named (fixes applied) against the truth, ATE before
and after, and the parameters recovered. Pass/fail against issue 15's targets is printed at
the end: true effects named on >= 90 % of the sequences, ATE falls >= 30 % wherever an effect
is present, nothing above 0.5 on the clean control.

The fix command of a round configures exactly the probe run the diagnosis already made for
that effect (td online + the run's models + the effect; vio.eval.diagnose.probe_plan), so the
benchmark copies RUN/diagnosis/probe_<effect> to the fix command's --out instead of running
it a second time (--rerun-fixes runs it through the real `vio` parser instead).

Usage:  .venv/bin/python bench/diagnose_bench.py [--out DIR] [--jobs 2] [--only NAME ...]
Results are also written to DIR/diagnose_bench.json.
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")   # before numpy: the estimator's dense solves are small

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

FIG8 = dict(route="figure8", speed=2.0, duration=30.0, still_start_s=1.0)
CASES = {   # name -> (effects, simulator settings); every run starts with td fixed at 0
    "clean": ([], FIG8),
    "time_offset": (["time_offset:td_ms=-12"], FIG8),
    "exposure": (["exposure:latency_ms=2"], FIG8),
    "clock_drift": (["clock_drift:ppm=200"], FIG8),
    "imu_batch": (["imu_batch:size=8"], FIG8),
    "rolling_shutter": (["rolling_shutter:line_us=30"], FIG8),
    "frame_drops": (["frame_drops:rate=0.03"], FIG8),
    "extrinsics": (["extrinsics:rot_deg=1,trans_cm=2"], FIG8),
    "clock_step": (["clock_step:t_s=15,ms=40"], FIG8),
    "exposure+clock_drift": (["exposure:latency_ms=2", "clock_drift:ppm=200"], FIG8),
    "rolling_shutter+extrinsics": (["rolling_shutter:line_us=30", "extrinsics:rot_deg=1,trans_cm=2"], FIG8),
    # weak excitation / no still start
    "weak_drift": (["clock_drift:ppm=80,td_ms=5"], dict(route="figure8", speed=1.2, duration=60.0, still_start_s=1.0)),
    "parked_offset": (["time_offset:td_ms=8"], dict(route="figure8", speed=2.0, duration=30.0, still_start_s=8.0)),
    "motion_start_offset": (["time_offset:td_ms=-12"], dict(route="slalom", speed=1.4, duration=30.0, still_start_s=0.0)),
    "shake_rolling_shutter": (["rolling_shutter:line_us=30"], dict(route="shake", speed=2.0, duration=20.0,
                                                                   still_start_s=0.0)),
    "motion_start_extrinsics": (["extrinsics:rot_deg=1,trans_cm=2"], dict(FIG8, still_start_s=0.0)),
}
MAX_ROUNDS = 4


def _ate(run):
    from vio.eval.cli_eval import evaluate_run
    try:
        return float(evaluate_run(run, plots=False)["ate_rmse_m"])
    except Exception as err:   # noqa: BLE001 - a benchmark row, not a crash
        return f"eval failed: {err}"


def _params(summary: dict, truth: dict, effects: list) -> list[str]:
    """'name truth -> estimate' for each effect whose parameter the fix run estimated."""
    from scipy.spatial.transform import Rotation
    out = []
    tm = truth["td_model"]
    th = summary.get("theta", {})
    names = [e.split(":")[0] for e in effects]
    if "exposure" in names and "exposure" in th:
        out.append(f"k {tm['k_exposure']:+.2f} -> {th['exposure']['value']:+.3f}")
    if "clock_drift" in names and "clock_drift_ppm" in summary:
        out.append(f"drift {tm['drift_s_per_s'] * 1e6:+.0f} -> {summary['clock_drift_ppm']['value']:+.1f} ppm")
    if "rolling_shutter" in names and "rolling_shutter" in th:
        out.append(f"line {truth['line_time_s'] * 1e6:.1f} -> {th['rolling_shutter']['value'] * 1e6:.2f} us")
    if "extrinsics" in names and summary.get("extrinsics"):
        Te = np.array(summary["extrinsics"]["T_BS_estimated"])
        Tt = np.array(truth["T_BS_cam_true"])
        Tw = np.array(truth["T_BS_cam_written"])
        rot = lambda A, B: np.degrees(Rotation.from_matrix(A[:3, :3] @ B[:3, :3].T).magnitude())   # noqa: E731
        out.append(f"rot err {rot(Tw, Tt):.2f} -> {rot(Te, Tt):.2f} deg, lever err "
                   f"{np.linalg.norm(Tw[:3, 3] - Tt[:3, 3]) * 100:.1f} -> {np.linalg.norm(Te[:3, 3] - Tt[:3, 3]) * 100:.1f} cm")
    if "time_offset" in names:
        out.append(f"td {truth['td_true_s'] * 1e3:+.1f} -> {summary['td_final_s'] * 1e3:+.2f} ms")
    if "frame_drops" in names:
        pre = summary.get("preprocess", {}).get("frame_drops", {})
        out.append(f"drops {len(truth['frames_dropped'])} -> {pre.get('dropped_frames')}")
    if "imu_batch" in names:
        pre = summary.get("preprocess", {}).get("imu_batch", {})
        out.append(f"burst 8 -> {pre.get('median_burst_size')}")
    return out


def _fix_run(finding: dict, rerun: bool) -> Path:
    """The fix command's run: the diagnosis's probe when it already is that run (the finding's
    fix_run, vio.eval.diagnose), copied to the command's --out; else run through the real parser."""
    import shutil
    from vio.cli import build_parser
    parser, modules = build_parser()
    args = parser.parse_args(shlex.split(finding["fix"])[1:] + ["--no-mcap", "--no-progress"])
    if finding.get("fix_run") and not rerun:
        shutil.rmtree(args.out, ignore_errors=True)
        shutil.copytree(finding["fix_run"], args.out)
        return Path(args.out)
    if modules["run"].main(args) != 0:
        raise RuntimeError(f"{finding['fix']} exited non-zero")
    return Path(args.out)


def run_case(name, out: Path, seed: int, rerun_fixes: bool = False) -> dict:
    from vio.pipeline import run_sequence
    from vio.datasets.sim import simulate
    from vio.eval.diagnose import diagnose_run

    effects, sim_kw = CASES[name]
    tag = name.replace("+", "_")
    seq = out / tag
    sim = simulate(seed=seed, effects=effects, **sim_kw)
    sim.write(seq)
    row = {"case": name, "effects": effects, "sim": sim_kw}
    run = out / f"{tag}_run"
    t0 = time.process_time()
    try:
        run_sequence(str(seq), str(run), td_mode="fixed", td_init_ms=0.0, models=[], progress=False,
                     output={"mcap": False, "progress": False})
    except Exception as err:   # noqa: BLE001 - a benchmark row, not a crash
        row["error"] = f"round-0 run failed: {type(err).__name__}: {err}"
        return row
    row["ate_before_m"] = _ate(run)
    steps = []
    cur = run
    for _ in range(MAX_ROUNDS):
        d = diagnose_run(cur, run_sequence=run_sequence)
        missing = [f for f in d["findings"] if f["fix"] and f["confidence"] > 0.5]
        steps.append({"run": str(cur), "clean": d["clean"],
                      "findings": [(f["effect"], f["status"], f["confidence"]) for f in d["findings"]],
                      "probe_errors": [pr["error"] for pr in (d.get("probes") or {}).values() if pr.get("error")]})
        if not missing:
            break
        top = missing[0]
        try:
            cur = _fix_run(top, rerun_fixes)
        except Exception as err:   # noqa: BLE001
            row["error"] = f"fix run failed: {type(err).__name__}: {err}"
            break
        steps[-1]["fix"] = top["effect"]
        steps[-1]["ate_m"] = _ate(cur)
    row["steps"] = steps
    row["named"] = [s_["fix"] for s_ in steps if s_.get("fix")]
    first = steps[0]["findings"]
    row["top"], row["confidence"] = (first[0][0], first[0][2]) if first else (None, 0.0)
    row["clean_first"] = steps[0]["clean"]
    row["max_missing_confidence_first"] = max([c for e, st, c in first] or [0.0])
    if cur != run:
        row["ate_after_m"] = _ate(cur)
        summ = json.loads((cur / "summary.json").read_text())
        row["params"] = _params(summ, sim.truth, effects)
        row["td_words_after"] = summ.get("td_final_words")
    row["cpu_s"] = time.process_time() - t0
    return row


def _truth_named(row) -> bool:
    """Every injected effect was named (its fix applied); clock_step and time_offset are both
    fixed by td online."""
    want = {e.split(":")[0] for e in row["effects"]}
    got = set(row.get("named", []))
    if "clock_step" in want and "time_offset" in got:
        got.add("clock_step")
    return want <= got


def _f(x, scale=1e3, fmt="{:.1f}"):
    return fmt.format(x * scale) if isinstance(x, float) else ("-" if x is None else str(x)[:20])


def _one(args):
    name, out, seed, rerun = args
    try:
        return run_case(name, Path(out), seed, rerun)
    except Exception as err:   # noqa: BLE001 - one broken case must not lose the table
        return {"case": name, "effects": CASES[name][0], "error": f"{type(err).__name__}: {err}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/diagnose_bench")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--jobs", type=int, default=1, help="cases run in parallel processes")
    ap.add_argument("--rerun-fixes", action="store_true", help="run each fix command instead of copying its probe")
    ap.add_argument("--only", nargs="*", choices=list(CASES), help="run only these cases")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = a.only or list(CASES)
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context
    from tqdm import tqdm
    jobs = [(n, str(out), a.seed, a.rerun_fixes) for n in names]
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, a.jobs), mp_context=get_context("spawn")) as ex:
        for row in tqdm(ex.map(_one, jobs), total=len(jobs), desc="diagnose bench", unit="case"):
            rows.append(row)
            (out / "diagnose_bench.json").write_text(json.dumps(rows, indent=2, default=str))
    print(f"\nseed {a.seed}; every loop starts from `vio run SEQ --td fixed --td-init-ms 0`; ATE in mm (SE3)")
    print("| sequence | injected | named (fix order) | first diagnosis: top (conf) | ATE before | ATE after | "
          "change | parameters truth -> estimate |")
    print("|---|---|---|---|---|---|---|---|")
    ok_named = ok_fall = n_fall = 0
    clean_ok = None
    for r in rows:
        inj = ", ".join(r["effects"]) or "none"
        if "steps" not in r:
            print(f"| {r['case']} | {inj} | {r.get('error')} | | | | | |")
            continue
        named = _truth_named(r)
        ok_named += named
        b, a_ = r.get("ate_before_m"), r.get("ate_after_m", r.get("ate_before_m"))
        ch = (a_ / b - 1.0) if isinstance(a_, float) and isinstance(b, float) and b > 0 else None
        if r["effects"]:
            n_fall += 1
            ok_fall += ch is not None and ch <= -0.30
        else:
            clean_ok = r["max_missing_confidence_first"] <= 0.5 and not r.get("named")
        print(f"| {r['case']} | {inj} | {' -> '.join(r['named']) or '-'}{'' if named else ' (MISSED)'} | "
              f"{r['top']} ({r['confidence']:.2f}) | {_f(b)} | {_f(a_)} | "
              f"{'-' if ch is None else f'{ch * 100:+.0f} %'} | {'; '.join(r.get('params', [])) or r.get('error', '-')} |")
    print(f"\ntrue effects named: {ok_named}/{len(rows)} ({ok_named / max(len(rows), 1) * 100:.0f} %, target >= 90 %)")
    print(f"ATE fell >= 30 %: {ok_fall}/{n_fall} sequences with an effect (target: all)")
    print(f"clean control quiet (nothing above 0.5, no fix): {clean_ok}")
    cpu = sum(r.get("cpu_s", 0.0) for r in rows)
    print(f"CPU time of the loop (main process of each case): {cpu / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
