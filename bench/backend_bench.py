"""Back-end benchmark (issue 3): prints figures, asserts nothing. Not run by the tests.

On the simulator's 60 s sequences (20 Hz camera, 200 Hz IMU, ~150 tracks, 0.7 px noise):
 1. slalom 3.4 m/s and figure8, td_true = -12 ms and -30 ms, td_init = 0: td_final error,
    sigma, time to converge within 0.5 ms;
 2. ATE (SE3-aligned) of the online run vs a run with the true td fixed, and with td fixed 0;
 3. corridor: share of `held`, td change; drive_park_drive: held in the park, td variation
    and position drift during the park;
 4. speed: realtime factor of single runs and the per-stage split.

    .venv/bin/python bench/backend_bench.py [--duration 60] [--out bench_out/backend] [--quick]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import vio  # noqa: F401  (single-threaded BLAS before numpy work)
from vio.pipeline import run_sequence
from vio.datasets.sim import simulate
from vio.eval.cli_eval import evaluate_run


def td_rows(run):
    rows = [l.strip().split(",") for l in open(Path(run) / "td.csv") if not l.startswith("#")]
    return (np.array([float(r[0]) for r in rows]), np.array([float(r[1]) for r in rows]),
            np.array([float(r[2]) for r in rows]), np.array([r[4] for r in rows]))


def converged_at(t, td, truth, tol=0.5e-3):
    bad = np.abs(td - truth) > tol
    if not bad.any():
        return 0.0
    i = np.nonzero(bad)[0][-1]
    return float(t[i] - t[0]) if i + 1 < len(t) else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", default="bench_out/backend")
    ap.add_argument("--quick", action="store_true", help="only slalom -12 ms")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}, python {platform.python_version()}")
    results = {"conditions": {"duration_s": a.duration, "camera_hz": 20, "imu_hz": 200, "pixel_noise_px": 0.7,
                              "loadavg": os.getloadavg()[0]}}
    cases = [("slalom", -12.0), ("slalom", -30.0), ("figure8", -12.0), ("figure8", -30.0)]
    if a.quick:
        cases = cases[:1]
    print("\n1-2. td recovery and ATE (SE3 alignment), td_init = 0")
    print(f"{'route':9s} {'td_true':>8s} {'td_final':>9s} {'err':>7s} {'sigma':>6s} {'conv@':>6s} "
          f"{'ATE online':>10s} {'ATE true-fixed':>14s} {'ATE fixed 0':>11s} {'RTF':>5s}")
    for route, td in cases:
        seq = out / f"{route}_{int(-td)}"
        if not seq.exists():
            simulate(route=route, speed=3.4, duration=a.duration, seed=11, effects=[f"time_offset:td_ms={td}"]).write(seq)
        row = {}
        for mode, init, tag in (("online", 0.0, "online"), ("fixed", td, "true_fixed"), ("fixed", 0.0, "fixed0")):
            run = out / f"{seq.name}_{tag}"
            s = run_sequence(seq, run, td_mode=mode, td_init_ms=init, progress=False)
            e = evaluate_run(run, plots=(tag == "online"))
            row[tag] = {"summary": {k: s[k] for k in ("td_final_s", "td_sigma_s", "realtime_factor", "wall_time_s", "stage_times_s", "status_counts")},
                        "ate_rmse_m": e["ate_rmse_m"]}
        t, tdv, sig, st = td_rows(out / f"{seq.name}_online")
        on = row["online"]["summary"]
        err = on["td_final_s"] - td * 1e-3
        conv = converged_at(t, tdv, td * 1e-3)
        row["online"]["converged_within_0.5ms_at_s"] = conv
        results[f"{route}_{td}"] = row
        print(f"{route:9s} {td:8.1f} {on['td_final_s'] * 1e3:9.3f} {err * 1e3:7.3f} {on['td_sigma_s'] * 1e3:6.3f} {conv:6.1f} "
              f"{row['online']['ate_rmse_m'] * 100:8.2f}cm {row['true_fixed']['ate_rmse_m'] * 100:12.2f}cm "
              f"{row['fixed0']['ate_rmse_m'] * 100:9.2f}cm {on['realtime_factor']:5.2f}")
        print(f"          |err| <= 0.1 ms: {abs(err) <= 1e-4}, <= 3 sigma: {abs(err) <= 3 * on['td_sigma_s']}, "
              f"ATE online / true-fixed = {row['online']['ate_rmse_m'] / row['true_fixed']['ate_rmse_m']:.2f}; "
              f"stages {on['stage_times_s']}")
    if not a.quick:
        print("\n3. observability: corridor and drive_park_drive (td_true = -12 ms, td_init = 0)")
        seq = out / "corridor"
        if not seq.exists():
            simulate(route="corridor", speed=3.4, duration=a.duration, seed=12, effects=["time_offset:td_ms=-12"]).write(seq)
        run_sequence(seq, out / "corridor_online", progress=False)
        t, tdv, sig, st = td_rows(out / "corridor_online")
        held = float(np.mean(st == "held"))
        print(f"corridor: held {held * 100:.0f}% of frames, td moved at most {np.abs(tdv).max() * 1e3:.3f} ms from its initial 0, "
              f"final sigma {sig[-1] * 1e3:.2f} ms")
        results["corridor"] = {"held_fraction": held, "max_td_change_ms": float(np.abs(tdv).max() * 1e3)}
        seq = out / "drive_park_drive"
        sim = simulate(route="drive_park_drive", speed=3.4, duration=a.duration, seed=13, effects=["time_offset:td_ms=-12"])
        if not seq.exists():
            sim.write(seq)
        run_sequence(seq, out / "dpd_online", progress=False)
        t, tdv, sig, st = td_rows(out / "dpd_online")
        (p0, p1), = [iv for iv in sim.truth["still_intervals_ns"] if iv[0] > sim.truth["t0_ns"] + 2e9]
        m = (t > p0 * 1e-9 + 0.3) & (t < p1 * 1e-9 - 0.3)
        traj = np.loadtxt(out / "dpd_online" / "trajectory.tum")
        mt = (traj[:, 0] > p0 * 1e-9 + 0.3) & (traj[:, 0] < p1 * 1e-9 - 0.3)
        drift = float(np.linalg.norm(traj[mt, 1:4] - traj[mt][0, 1:4], axis=1).max())
        print(f"drive_park_drive: park {(p1 - p0) * 1e-9:.1f} s, held {np.mean(st[m] == 'held') * 100:.0f}% of park frames, "
              f"td varies {np.ptp(tdv[m]) * 1e3:.4f} ms there, position drift {drift * 100:.2f} cm; final td "
              f"{tdv[-1] * 1e3:.2f} ms")
        results["drive_park_drive"] = {"park_s": (p1 - p0) * 1e-9, "held_fraction_in_park": float(np.mean(st[m] == "held")),
                                       "td_ptp_in_park_ms": float(np.ptp(tdv[m]) * 1e3), "drift_in_park_m": drift,
                                       "td_final_ms": float(tdv[-1] * 1e3)}
    (out / "backend_bench.json").write_text(json.dumps(results, indent=2, default=float))
    print(f"\nwritten {out / 'backend_bench.json'}")


if __name__ == "__main__":
    main()
