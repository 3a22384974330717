"""Consistency benchmark (issue 14, item 3): the td NEES and the pose NEES (position, yaw)
over many seeds of a simulated sequence, against their 95 % chi-square bounds.

Each seed: `vio simulate` (default: figure-8 at 2.0 m/s, 1 px track noise as the estimator
assumes, 30 s, camera stamps 12 ms late: td = -12 ms), `vio run` from td_init = 0, then per frame:
- td NEES = (td - td_true)^2 / sigma^2 from td.csv (1 dof; every frame with sigma > 0,
  estimating or held: a held td's sigma must cover its error too);
- pose NEES of the newest keyframe's estimate at that frame against its marginal covariance
  (cov.npz `pose`, `pose_cov`: the filter estimate, not the refined trajectory.tum), in the
  estimator's world frame after the 4-DoF gauge (position, yaw about gravity) is tied to the
  ground truth at the first estimated frame (the estimator fixes it there: its first
  keyframe's prior). Position 3 dof; yaw 1 dof (rotation error about gravity).
A consistent estimator has mean NEES = dof. With M runs, the run average at one frame lies
within chi2(dof M)/M's 95 % interval (OpenVINS's test, Huang et al.); printed: the mean over
frames of the run average, the interval, and the fraction of frames inside it.

    python bench/nees_bench.py [--seeds 0-9] [--jobs 2] [--config my.yaml] [--out DIR]
                               [--sim "--route figure8 --speed 2.0"] [--duration 30]

Nothing asserted. OMP_NUM_THREADS=1.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TD_MS = -12.0
# the track noise the estimator assumes (vision.pixel_sigma_px, 1 px; the simulator's default
# is 0.7 px): a NEES test needs the model's noise to be the data's
SIM = "--route figure8 --speed 2.0 --pixel-noise 1.0"


def seeds_of(text: str) -> list:
    if "-" in text and "," not in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",") if x.strip()]


def run_seed(job) -> dict:
    seed, out, duration, sim, config, tag = job
    vio = str(Path(sys.executable).with_name("vio"))
    # the simulate arguments are in the name: a sequence is reused only for the same ones
    seq = out / f"nees_{hashlib.sha1(sim.encode()).hexdigest()[:8]}_s{seed}_{duration:g}s"
    if not seq.with_name(seq.name + ".truth.json").exists():      # written last by simulate
        cmd = [vio, "simulate", *shlex.split(sim), "--duration", str(duration), "--seed", str(seed),
               "--effect", f"time_offset:td_ms={TD_MS:g}", "--out", str(seq), "--force"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            return {"seed": seed, "error": "simulate: " + (r.stderr.strip().splitlines() or ["?"])[-1]}
    run = out / f"{seq.name}_run{tag}"
    cmd = [vio, "run", str(seq), "--out", str(run), "--td-init-ms", "0", "--no-progress", "--no-mcap"]
    if config:
        cmd += ["--config", config]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        return {"seed": seed, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    return {"seed": seed, **nees_of_run(seq, run)}


def nees_of_run(seq: Path, run: Path) -> dict:
    from vio.datasets.io import load_sequence
    from vio.eval.metrics import interpolate_poses, poses_from_groundtruth
    s = json.loads((run / "summary.json").read_text())
    td = np.loadtxt(run / "td.csv", delimiter=",", usecols=(0, 1, 2), comments="#", ndmin=2)
    ok = td[:, 2] > 0
    td_nees = (td[ok, 1] - TD_MS * 1e-3) ** 2 / td[ok, 2] ** 2
    z = np.load(run / "cov.npz")
    t, C, T = z["t_s"], z["pose_cov"], z["pose"]
    gt = poses_from_groundtruth(load_sequence(seq).gt)
    keep = (t >= gt.t_s[0]) & (t <= gt.t_s[-1])
    t, C, T = t[keep], C[keep], T[keep]
    g = interpolate_poses(gt, t)
    Rg = g.R.as_matrix()
    Re, pe = T[:, :, :3], T[:, :, 3]
    # the gauge: ground truth in the estimator's world, tied at the first frame by a rotation
    # about the vertical (both worlds have gravity along -z) and a translation
    dR = Re[0] @ Rg[0].T
    yaw = np.arctan2(dR[1, 0], dR[0, 0])
    Ra = Rotation.from_euler("z", yaw).as_matrix()
    pg = g.p @ Ra.T
    pg += pe[0] - pg[0]
    Rg = Ra[None] @ Rg
    # errors in the estimator's conventions: R_true = R Exp(dth_b), p_true = p + R dt_b, so
    # world errors dth_w = R dth_b, dp_w = p_true - p, covariance A C A', A = diag(R, R)
    dth_w = np.einsum("nij,nj->ni", Re, Rotation.from_matrix(np.transpose(Re, (0, 2, 1)) @ Rg).as_rotvec())
    dp_w = pg - pe
    A = np.zeros((len(t), 6, 6))
    A[:, :3, :3] = Re
    A[:, 3:, 3:] = Re
    Cw = A @ C @ np.transpose(A, (0, 2, 1))
    Cp = Cw[:, 3:, 3:]
    pos_nees = np.einsum("ni,ni->n", dp_w, np.linalg.solve(Cp, dp_w[:, :, None])[:, :, 0])
    yaw_nees = dth_w[:, 2] ** 2 / Cw[:, 2, 2]
    first = slice(1, None)           # the gauge frame itself has zero error by construction
    return {"t_td": td[ok, 0].tolist(), "td_nees": td_nees.tolist(), "t_pose": t[first].tolist(),
            "pos_nees": pos_nees[first].tolist(), "yaw_nees": yaw_nees[first].tolist(),
            "td_err_ms": (s["td_final_s"] - TD_MS * 1e-3) * 1e3, "td_sigma_ms": s["td_sigma_s"] * 1e3,
            "pos_err_final_m": float(np.linalg.norm(dp_w[-1])),
            "pos_sigma_final_m": float(np.sqrt(np.trace(Cp[-1]))),
            "yaw_err_final_deg": float(np.rad2deg(dth_w[-1, 2])),
            "yaw_sigma_final_deg": float(np.rad2deg(np.sqrt(Cw[-1, 2, 2]))),
            "rt_per_cpu": s.get("realtime_per_cpu_s")}


def summarise(runs: list, key_t: str, key: str, dof: int) -> dict:
    """Mean over frames of the run-averaged NEES (frames common to all runs: the first run's
    stamps matched within 20 ms, less than half a frame period - the rows are stamped in IMU
    time, t_cam + the td estimate, which differs between runs by up to a few ms), the 95 %
    interval of that average, and the fraction inside."""
    M = len(runs)
    t0 = np.asarray(runs[0][key_t])
    vals = []
    for r in runs:
        t, v = np.asarray(r[key_t]), np.asarray(r[key])
        j = np.clip(np.searchsorted(t, t0), 1, len(t) - 1)
        j = np.where(np.abs(t[j - 1] - t0) < np.abs(t[j] - t0), j - 1, j)
        near = np.abs(t[j] - t0) < 0.02
        vals.append(np.where(near, v[j], np.nan))
    V = np.array(vals)
    common = ~np.isnan(V).any(axis=0)
    avg = V[:, common].mean(axis=0)
    lo, hi = chi2.ppf(0.025, dof * M) / M, chi2.ppf(0.975, dof * M) / M
    return {"mean": float(avg.mean()), "median": float(np.median(avg)), "lo": lo, "hi": hi,
            "inside": float(np.mean((avg >= lo) & (avg <= hi))), "frames": int(common.sum()), "dof": dof}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--sim", default=SIM, help="vio simulate arguments (td and duration are set here)")
    ap.add_argument("--config", default=None, help="YAML overlaid on the default config of every run")
    ap.add_argument("--out", default="/tmp/nees_bench")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config = str(Path(a.config).resolve()) if a.config else None
    tag = "_" + Path(config).stem if config else ""
    seeds = seeds_of(a.seeds)
    with ProcessPoolExecutor(a.jobs) as ex:
        res = list(ex.map(run_seed, [(sd, out, a.duration, a.sim, config, tag) for sd in seeds]))
    ok = [r for r in res if "error" not in r]
    print(f"config: {config or 'default'}; simulate {a.sim}; {a.duration:g} s; td = {TD_MS:g} ms "
          f"(camera stamps {-TD_MS:g} ms late), td_init 0; {len(ok)} of {len(res)} runs")
    print(f"{'seed':>4s} {'td err[ms]':>12s} {'pos err/sig final[m]':>21s} {'yaw err/sig[deg]':>17s} "
          f"{'td NEES':>8s} {'pos NEES':>9s} {'yaw NEES':>9s} {'x rt/cpu':>8s}")
    for r in res:
        if "error" in r:
            print(f"{r['seed']:4d} FAILED: {r['error']}")
            continue
        print(f"{r['seed']:4d} {r['td_err_ms']:+7.3f}±{r['td_sigma_ms']:.3f} "
              f"{r['pos_err_final_m']:10.3f}/{r['pos_sigma_final_m']:.3f} "
              f"{r['yaw_err_final_deg']:+8.2f}/{r['yaw_sigma_final_deg']:.2f} "
              f"{np.mean(r['td_nees']):8.2f} {np.mean(r['pos_nees']):9.2f} {np.mean(r['yaw_nees']):9.2f} "
              f"{r['rt_per_cpu'] or float('nan'):8.2f}")
    if len(ok) < 2:
        return
    summary = {}
    print(f"run-averaged NEES over {len(ok)} runs (consistent: mean = dof, inside the 95 % interval):")
    for name, kt, k, dof in (("td", "t_td", "td_nees", 1), ("position", "t_pose", "pos_nees", 3),
                             ("yaw", "t_pose", "yaw_nees", 1)):
        s = summarise(ok, kt, k, dof)
        summary[name] = s
        print(f"  {name:9s} dof {dof}: mean {s['mean']:7.2f}  median {s['median']:6.2f}  95 % interval "
              f"[{s['lo']:.2f}, {s['hi']:.2f}]  inside {100 * s['inside']:5.1f} % of {s['frames']} frames")
    (out / f"nees_bench{tag}.json").write_text(json.dumps({"summary": summary, "runs": [
        {k: v for k, v in r.items() if not isinstance(v, list)} for r in res]}, indent=2))


if __name__ == "__main__":
    main()
