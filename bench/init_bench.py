"""Initialisation benchmark (issue: start wherever a recording starts).

Simulates each case (30 s, no still start unless said, camera stamps 12 ms late: td = -12 ms),
runs `vio run` from td_init = 0 and prints, per case: how it initialised, when (the first
state after the first frame, and the newest frame the decision used), the final td error
and the ATE (SE3, evo-style) against the simulator's ground truth. Nothing asserted.

    python bench/init_bench.py [--cases f8_1.2,slalom_1.4] [--seeds 0,1] [--jobs 2]
                               [--config my.yaml] [--out /tmp/init_bench] [--bound]

--config is passed to every `vio run` (to compare configurations on the same sequences:
sequences already simulated under --out are reused). With several seeds the last rows give,
per case, the mean |td error| and the mean ATE over the seeds.

--bound adds, per run, the Cramer-Rao bound of td on the sequence (vio.eval.td_bound: a batch
over every frame and whole tracks at the ground truth, the configuration's pixel sigma) and
the run's information efficiency (bound / its final sigma)^2, and that batch's own td error
on the same noise draw (what an efficient estimator would have got here); the mean |td error|
an efficient estimator reaches is ~0.8 x the bound.

CPU seconds are per case (process time of the run), OMP_NUM_THREADS=1.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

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


def simulated(name: str, seed: int, out: Path, duration: float):
    """(the sequence folder of case `name`, seed, under out, simulated unless it exists;
    an error message or None)."""
    vio = str(Path(sys.executable).with_name("vio"))
    seq = out / f"{name}_s{seed}_{duration:g}s"
    if not seq.with_name(seq.name + ".truth.json").exists():    # written last by simulate
        sim = [vio, "simulate", *CASES[name], "--duration", str(duration), "--seed", str(seed),
               "--effect", f"time_offset:td_ms={TD_MS:g}", "--out", str(seq), "--force"]
        r = subprocess.run(sim, capture_output=True, text=True)
        if r.returncode:
            return seq, "simulate: " + r.stderr.strip().splitlines()[-1]
    return seq, None


def run_case(job) -> dict:
    name, seed, out, duration, config, tag, bound = job
    vio = str(Path(sys.executable).with_name("vio"))
    seq, err = simulated(name, seed, out, duration)
    if err:
        return {"case": name, "seed": seed, "error": err}
    run = out / f"{seq.name}_run{tag}"
    cmd = [vio, "run", str(seq), "--out", str(run), "--td-init-ms", "0", "--no-progress", "--no-mcap"]
    if config:
        cmd += ["--config", config]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        return {"case": name, "seed": seed, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    r = subprocess.run([vio, "eval", str(run)], capture_output=True, text=True)
    s = json.loads((run / "summary.json").read_text())
    e = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else {}
    res = {"case": name, "seed": seed, "init": s.get("initialisation"), "init_time_s": s.get("init_time_s"),
            "decided_s": s.get("init_decided_at_s"),
            "td_err_ms": (s["td_final_s"] - TD_MS * 1e-3) * 1e3, "td_sigma_ms": s["td_sigma_s"] * 1e3,
            "ate_m": e.get("ate_rmse_m"), "rt_per_cpu": s.get("realtime_per_cpu_s"),
            "parked_drift_m": park_drift(seq, run)}
    if bound:
        res["td_bound_ms"], res["td_batch_err_ms"] = td_bound_ms(seq, config)
    return res


def td_bound_ms(seq: Path, config) -> tuple:
    """(the Cramer-Rao bound of td on seq, the batch's own td error there) [ms]
    (vio.eval.td_bound) under the run's config."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from vio.configs.loader import load_config
    from vio.datasets.io import load_sequence
    from vio.eval.td_bound import td_bound
    b = td_bound(load_sequence(seq, repair=True), load_config(config), TD_MS * 1e-3)
    return b["sigma_td_bound_s"] * 1e3, b["td_batch_error_s"] * 1e3


def park_drift(seq: Path, run: Path):
    """Largest distance the estimate moves while the ground truth is parked (|v| < 1 mm/s)
    at the start, or None when the sequence does not start parked."""
    import numpy as np
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from vio.datasets.io import load_sequence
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
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--config", default=None, help="YAML overlaid on the default config of every run")
    ap.add_argument("--out", default="/tmp/init_bench")
    ap.add_argument("--bound", action="store_true", help="also the Cramer-Rao bound of td and the efficiency")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [c for c in a.cases.split(",") if c]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; known: {', '.join(CASES)}")
    seeds = [int(x) for x in a.seeds.split(",") if x.strip()]
    config = str(Path(a.config).resolve()) if a.config else None
    tag = "_" + Path(config).stem if config else ""
    jobs = [(n, sd, out, a.duration, config, tag, a.bound) for n in names for sd in seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        res = list(ex.map(run_case, jobs))
    print(f"config: {config or 'default'}; seeds {seeds}; {a.duration:g} s; td = {TD_MS:g} ms "
          f"(camera stamps {-TD_MS:g} ms late), td_init 0")
    print(f"{'case':16s} {'seed':>4s} {'init':7s} {'t0[s]':>6s} {'dec[s]':>6s} {'td err[ms]':>11s} "
          f"{'ATE[m]':>7s} {'park[m]':>8s} {'x rt/cpu':>8s}")
    for r in res:
        if "error" in r:
            print(f"{r['case']:16s} {r['seed']:4d} FAILED: {r['error']}")
            continue
        f = lambda v, fmt: (fmt % v) if v is not None else "-"
        print(f"{r['case']:16s} {r['seed']:4d} {r['init']:7s} {f(r['init_time_s'], '%6.2f')} {f(r['decided_s'], '%6.2f')} "
              f"{r['td_err_ms']:+7.2f}±{r['td_sigma_ms']:.2f} {f(r['ate_m'], '%7.3f')} "
              f"{f(r['parked_drift_m'], '%8.3f')} {f(r['rt_per_cpu'], '%8.2f')}"
              + (f"  bound {r['td_bound_ms']:.2f} ms, efficiency {100 * (r['td_bound_ms'] / r['td_sigma_ms']) ** 2:3.0f} %, "
                 f"batch td err {r['td_batch_err_ms']:+.2f} ms"
                 if "td_bound_ms" in r else ""))
    if len(seeds) > 1:
        print("mean over seeds (failed runs count as such):")
        for n in names:
            rr = [r for r in res if r["case"] == n and "error" not in r]
            nf = sum(1 for r in res if r["case"] == n and "error" in r)
            if not rr:
                print(f"  {n:16s} all failed")
                continue
            m = lambda k: float(np.mean([abs(r[k]) for r in rr if r[k] is not None] or [np.nan]))
            eff = ""
            if all("td_bound_ms" in r for r in rr):
                e = [100 * (r["td_bound_ms"] / r["td_sigma_ms"]) ** 2 for r in rr]
                eff = (f"  bound {m('td_bound_ms'):.2f} ms  sigma {m('td_sigma_ms'):.2f} ms  efficiency {np.mean(e):.0f} %"
                       f"  batch |td err| {m('td_batch_err_ms'):.2f} ms")
            print(f"  {n:16s} init {m('init_time_s'):5.2f} s  |td err| {m('td_err_ms'):5.2f} ms  "
                  f"ATE {m('ate_m'):6.3f} m  failed {nf}{eff}")
    (out / f"init_bench{tag}.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
