"""Benchmark of the missing-effect loop (printed, not run by pytest): 60 s simulated sequences,
one per effect of shared/FORMATS.md plus a clean control and two combined effects. For each:
run without the effect's model, `vio diagnose`, run the top finding's fix command, and repeat
on the fixed run while a missing effect above 0.5 remains (one step per injected effect); report

    true effect | top finding (confidence) | ATE without / with the fix | parameter truth vs estimate

Usage:  .venv/bin/python bench/diagnose_bench.py [--out DIR] [--duration 60] [--only NAME ...]
Results are also written to DIR/diagnose_bench.json. Runs take about 1-3x real time each (three
per case: the run, the diagnosis probe and the fix).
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

CASES = {   # name -> (effects, td mode of the run without the fix)
    "clean": ([], "online"),
    "time_offset": (["time_offset:td_ms=-12"], "fixed"),
    "exposure": (["exposure:latency_ms=2"], "online"),
    "clock_drift": (["clock_drift:ppm=200"], "online"),
    "imu_batch": (["imu_batch:size=8"], "online"),
    "rolling_shutter": (["rolling_shutter:line_us=30"], "online"),
    "frame_drops": (["frame_drops:rate=0.03"], "online"),
    "extrinsics": (["extrinsics:rot_deg=1,trans_cm=2"], "online"),
    "exposure+clock_drift": (["exposure:latency_ms=2", "clock_drift:ppm=200"], "online"),
    "rolling_shutter+extrinsics": (["rolling_shutter:line_us=30", "extrinsics:rot_deg=1,trans_cm=2"], "online"),
}


def _ate(run):
    from vio_eval.cli_eval import evaluate_run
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


def run_case(name, out: Path, duration: float, seed: int) -> dict:
    from vio.cli import build_parser
    from vio.pipeline import run_sequence
    from vio_datasets.sim import simulate
    from vio_eval.diagnose import diagnose_run

    effects, td_mode = CASES[name]
    tag = name.replace("+", "_")
    seq = out / tag
    sim = simulate(route="figure8", speed=3.0, duration=duration, seed=seed, effects=effects, still_start_s=1.0)
    sim.write(seq)
    row = {"case": name, "effects": effects}
    run = out / f"{tag}_run"
    t0 = time.perf_counter()
    try:
        run_sequence(str(seq), str(run), td_mode=td_mode, td_init_ms=0.0, models=[], progress=False,
                     output={"mcap": False, "progress": False})
    except Exception as err:   # noqa: BLE001
        row["error"] = f"run without the model failed: {type(err).__name__}: {err}"
        return row
    row["ate_before_m"] = _ate(run)
    # the loop: diagnose, run the top finding's fix, diagnose that run, ... (one step per effect)
    parser, modules = build_parser()
    steps = []
    cur = run
    for _ in range(max(1, len(effects))):
        d = diagnose_run(cur)
        missing = [f for f in d["findings"] if f["fix"] and f["confidence"] > 0.5]
        top = d["findings"][0]
        steps.append({"run": str(cur), "top": top["effect"], "confidence": top["confidence"], "clean": d["clean"],
                      "findings": [(f["effect"], f["confidence"]) for f in d["findings"]]})
        if not missing:
            break
        args = parser.parse_args(shlex.split(missing[0]["fix"])[1:] + ["--no-mcap", "--no-progress"])
        try:
            modules["run"].main(args)
        except Exception as err:   # noqa: BLE001
            row["error"] = f"fix run failed: {type(err).__name__}: {err}"
            break
        steps[-1]["fix"] = missing[0]["fix"]
        cur = Path(args.out)
    row["steps"] = steps
    row["top"], row["confidence"], row["clean"] = steps[0]["top"], steps[0]["confidence"], steps[0]["clean"]
    row["fixes"] = [s["fix"].split("--model")[-1].strip() if "--model" in s["fix"] else "--td online"
                    for s in steps if s.get("fix")]
    if cur != run:
        row["ate_after_m"] = _ate(cur)
        summ = json.loads((cur / "summary.json").read_text())
        row["params"] = _params(summ, sim.truth, effects)
    row["wall_s"] = time.perf_counter() - t0
    return row


def _f(x, scale=1e3, fmt="{:.1f}"):
    return fmt.format(x * scale) if isinstance(x, float) else ("-" if x is None else str(x)[:20])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/diagnose_bench")
    ap.add_argument("--duration", type=float, default=60.0, help="sequence length [s]")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--only", nargs="*", choices=list(CASES), help="run only these cases")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    from tqdm import tqdm
    for name in tqdm(a.only or list(CASES), desc="diagnose bench", unit="case"):
        rows.append(run_case(name, out, a.duration, a.seed))
        (out / "diagnose_bench.json").write_text(json.dumps(rows, indent=2, default=str))
    print(f"\n{a.duration:g} s figure8 at 3 m/s, seed {a.seed}; ATE in mm (SE3-aligned)")
    print("| true effect | top finding (confidence) | fixes applied | ATE without fix | ATE with fix | parameter truth -> estimate |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "top" not in r:
            print(f"| {r['case']} | {r.get('error')} | | | |")
            continue
        top = "clean (none > 0.5)" if r["clean"] else f"{r['top']} ({r['confidence']:.2f})"
        if r["clean"]:
            top += f", highest {r['top']} {r['confidence']:.2f}"
        print(f"| {r['case']} | {top} | {', '.join(r.get('fixes', [])) or '-'} | {_f(r.get('ate_before_m'))} | {_f(r.get('ate_after_m'))} | "
              f"{'; '.join(r.get('params', [])) or r.get('error', '-')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
