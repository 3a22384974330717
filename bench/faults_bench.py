"""Faults benchmark (issue: survive what real recordings do).

Simulates clean sequences (several routes and seeds; camera stamps 12 ms late: td = -12 ms),
injects one fault at a time into a copy of the folder (vio.datasets.sim.faults), runs
`vio run` from td_init = 0 and prints per fault: ATE (SE3) against the clean run's, the final
td error and what the run reported (IMU gap counters, complete flag, errors). Nothing
asserted; CPU seconds per run with OMP_NUM_THREADS=1.

    python bench/faults_bench.py [--routes slalom:3.4,figure8:2.0] [--seeds 0,1] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TD_MS = -12.0
NO_OUT = {"output": {"mcap": False, "progress": False}}


def faults_table():
    from vio.datasets.sim import faults as F
    return [
        ("IMU gap 0.4 s", lambda d: F.drop_imu(d, 10.0, 10.4), TD_MS),
        ("IMU gap 2.0 s", lambda d: F.drop_imu(d, 10.0, 12.0), TD_MS),
        ("camera blackout 2 s", lambda d: F.camera_blackout(d, 10.0, 12.0), TD_MS),
        ("camera clock step +40 ms", lambda d: F.camera_step(d, 12.0, 40.0), TD_MS - 40.0),
        ("camera 150 ms late", lambda d: F.camera_delay(d, 138.0), TD_MS - 138.0),
        ("accel saturated 0.5 s", lambda d: F.imu_saturate(d, 10.0, 10.5), TD_MS),
        ("accel junk 0.5 s", lambda d: F.imu_saturate(d, 10.0, 10.5, None), TD_MS),
        # the saturation again, not removed on input: the failure checks and re-initialisation
        ("diverged (sat. kept)", lambda d: F.imu_saturate(d, 10.0, 10.5), TD_MS,
         {"imu": {"remove_bad_samples": False}}),
    ]


def run_one(d: Path, out: Path, td_true_ms: float, cfg: dict | None = None):
    from vio.pipeline import run_sequence
    from vio.errors import VioError
    from vio.eval.cli_eval import evaluate_run
    try:
        s = run_sequence(d, out, progress=False, td_init_ms=0.0, **NO_OUT, **(cfg or {}))
    except VioError as e:
        return {"error": str(e)}
    ate = evaluate_run(out)["ate_rmse_m"]
    c = s["counters"]
    said = []
    if c.get("imu0/data.csv:gaps"):
        said.append(f"{c['imu0/data.csv:gaps']} IMU gap(s), {c.get('imu0:gap_seconds', 0):.2f} s")
    if c.get("cam0/data.csv:gaps"):
        said.append(f"{c['cam0/data.csv:gaps']} camera gap(s)")
    for k in ("imu0:saturated_samples_removed", "imu0:junk_samples_removed"):
        if c.get(k):
            said.append(f"{c[k]} {k.split(':')[1].split('_')[0]} IMU samples removed")
    for r in s.get("reinitialisations") or []:
        said.append(f"failure at {r['t_s']:.1f} s ({r['reason'].split(' ')[0]}), "
                    f"re-initialised at {r.get('resumed_at_s', float('nan')):.1f} s")
    for cs in s.get("clock_steps") or []:
        said.append(f"clock step {1e3 * cs['size_s']:+.1f} ms detected")
    if s.get("counters", {}).get("frames_skipped_outside_imu"):
        said.append(f"{c['frames_skipped_outside_imu']} frames outside the IMU")
    said.append(f"init {s['initialisation']} at {s['init_decided_at_s']:.2f} s")
    return {"ate_m": ate, "td_err_ms": s["td_final_s"] * 1e3 - td_true_ms,
            "td_sigma_ms": s["td_sigma_s"] * 1e3, "said": "; ".join(said),
            "cpu_s": s["cpu_time_s"], "duration_s": s["duration_s"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", default="slalom:3.4,figure8:2.0")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--duration", type=float, default=24.0)
    ap.add_argument("--out", default="/tmp/faults_bench")
    a = ap.parse_args()
    from vio.datasets.sim import core as sim_core
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    results = []
    for rs in a.routes.split(","):
        route, speed = rs.split(":")
        for seed in [int(x) for x in a.seeds.split(",")]:
            tag = f"{route}{speed}_s{seed}"
            sim = sim_core.simulate(route=route, speed=float(speed), duration=a.duration, seed=seed,
                                    effects=[f"time_offset:td_ms={TD_MS:g}"])
            d0 = sim.write(out / tag / "clean")
            clean = run_one(d0, out / tag / "run_clean", TD_MS)
            results.append((tag, "clean", clean, clean))
            for name, inject, td_true, *cfg in faults_table():
                d = out / tag / name.replace(" ", "_").replace("(", "").replace(")", "")
                shutil.copytree(d0, d)
                inject(d)
                results.append((tag, name, run_one(d, out / tag / ("run_" + d.name), td_true,
                                                   cfg[0] if cfg else None), clean))
    print(f"{'sequence':16s} {'fault':26s} {'ATE[m]':>7s} {'x clean':>7s} {'td err[ms]':>12s}  reported")
    for tag, name, r, clean in results:
        if "error" in r:
            print(f"{tag:16s} {name:26s} FAILED: {r['error']}")
            continue
        x = r["ate_m"] / clean["ate_m"] if "ate_m" in clean else float("nan")
        print(f"{tag:16s} {name:26s} {r['ate_m']:7.3f} {x:7.1f} {r['td_err_ms']:+7.2f}±{r['td_sigma_ms']:.2f}  {r['said']}")
    (out / "faults_bench.json").write_text(json.dumps([dict(seq=t, fault=n, **r) for t, n, r, _ in results], indent=2))


if __name__ == "__main__":
    main()
