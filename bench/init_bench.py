"""Initialisation benchmark (issue: start wherever a recording starts).

Simulates each case (30 s, no still start unless said, camera stamps 12 ms late: td = -12 ms),
runs `vio run` from td_init = 0 and prints, per case: how it initialised, when (the first
state after the first frame, and the newest frame the decision used), the final td error
and the ATE (SE3, evo-style) against the simulator's ground truth. Nothing asserted.

    python bench/init_bench.py [--cases f8_1.2,slalom_1.4] [--jobs 2] [--out /tmp/init_bench]

CPU seconds are per case (process time of the run), OMP_NUM_THREADS=1.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

TD_MS = -12.0
# name -> simulate arguments
CASES = {
    "f8_1.2": ["--route", "figure8", "--speed", "1.2", "--still-start", "0"],
    "f8_2.0": ["--route", "figure8", "--speed", "2.0", "--still-start", "0"],
    "slalom_1.0": ["--route", "slalom", "--speed", "1.0", "--still-start", "0"],
    "slalom_1.4": ["--route", "slalom", "--speed", "1.4", "--still-start", "0"],
    "shake": ["--route", "shake", "--speed", "2.0", "--still-start", "0"],
    "v101like": ["--route", "figure8", "--speed", "1.2", "--still-start", "0", "--preset", "v101like"],
    "outliers30": ["--route", "slalom", "--speed", "1.4", "--still-start", "0", "--outliers", "0.3"],
    "park_vibration": ["--route", "drive_park_drive", "--speed", "1.4", "--still-start", "4",
                       "--vibration", "0.3"],
    "park_accel_bias": ["--route", "drive_park_drive", "--speed", "1.4", "--still-start", "8",
                        "--accel-bias", "0.2"],
}


def run_case(name: str, out: Path, duration: float) -> dict:
    vio = str(Path(sys.executable).with_name("vio"))
    seq = out / name
    sim = [vio, "simulate", *CASES[name], "--duration", str(duration), "--effect",
           f"time_offset:td_ms={TD_MS:g}", "--out", str(seq), "--force"]
    r = subprocess.run(sim, capture_output=True, text=True)
    if r.returncode:
        return {"case": name, "error": "simulate: " + r.stderr.strip().splitlines()[-1]}
    run = out / (name + "_run")
    t0 = time.process_time()
    r = subprocess.run([vio, "run", str(seq), "--out", str(run), "--td-init-ms", "0",
                        "--no-progress"], capture_output=True, text=True)
    if r.returncode:
        return {"case": name, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    r = subprocess.run([vio, "eval", str(run)], capture_output=True, text=True)
    s = json.loads((run / "summary.json").read_text())
    e = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else {}
    cpu = s.get("cpu_time_s")
    return {"case": name, "init": s.get("initialisation"), "init_time_s": s.get("init_time_s"),
            "decided_s": s.get("init_decided_at_s"),
            "td_err_ms": (s["td_final_s"] - TD_MS * 1e-3) * 1e3, "td_sigma_ms": s["td_sigma_s"] * 1e3,
            "ate_m": e.get("ate_rmse_m"), "rt_per_cpu": s.get("realtime_per_cpu_s"),
            "parked_drift_m": park_drift(seq, run)}


def park_drift(seq: Path, run: Path):
    """Largest distance the estimate moves while the ground truth is parked (|v| < 1 mm/s)
    at the start, or None when the sequence does not start parked."""
    import numpy as np
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from vio_datasets.io import load_sequence
    gt = load_sequence(seq).gt
    if gt is None or gt.v is None:
        return None
    sp = np.linalg.norm(gt.v, axis=1)
    moving = np.nonzero(sp > 1e-3)[0]
    if len(moving) == 0 or moving[0] == 0:
        return None
    t_onset = gt.t_ns[moving[0]] * 1e-9
    est = np.loadtxt(run / "trajectory.tum", comments="#")
    park = est[est[:, 0] < t_onset - 0.1]
    if len(park) < 2:
        return None
    return float(np.max(np.linalg.norm(park[:, 1:4] - park[0, 1:4], axis=1)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", default="/tmp/init_bench")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [c for c in a.cases.split(",") if c]
    with ProcessPoolExecutor(a.jobs) as ex:
        res = list(ex.map(run_case, names, [out] * len(names), [a.duration] * len(names)))
    print(f"{'case':16s} {'init':7s} {'t0[s]':>6s} {'dec[s]':>6s} {'td err[ms]':>11s} "
          f"{'ATE[m]':>7s} {'park[m]':>8s} {'x rt/cpu':>8s}")
    for r in res:
        if "error" in r:
            print(f"{r['case']:16s} FAILED: {r['error']}")
            continue
        f = lambda v, fmt: (fmt % v) if v is not None else "-"
        print(f"{r['case']:16s} {r['init']:7s} {f(r['init_time_s'], '%6.2f')} {f(r['decided_s'], '%6.2f')} "
              f"{r['td_err_ms']:+7.2f}±{r['td_sigma_ms']:.2f} {f(r['ate_m'], '%7.3f')} "
              f"{f(r['parked_drift_m'], '%8.3f')} {f(r['rt_per_cpu'], '%8.2f')}")
    (out / "init_bench.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
