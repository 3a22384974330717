"""Side by side with OpenVINS on OpenVINS's own simulator (issue 14, item 1).

Unpacks shared/benchmarks/openvins_udel_gore_td20.tar.xz (udel_gore, mono, 170.4 s, true
td = +20 ms, not written in the sequence; see shared/benchmarks/README.md), runs this project
on it from its own initialisation with td online from 0, and prints one row for OpenVINS and
one for this project. Nothing asserted.

    OMP_NUM_THREADS=1 python bench/openvins_side_by_side.py [--work /tmp/ov_bench]
        [--out /tmp/ov_bench/out] [--tag fix] [--rerun] [--progress] [--config YAML]

Measured, for both rows alike: td error = td_est - 20 ms (t_imu = t_cam + td) over time; its
RMS over the second half of the sequence span (the same absolute times for both); the final
td error and sigma; the share of td rows (frames for us, filter updates for OpenVINS) with
|td error| <= 3 sigma; ATE after SE3 alignment (no scale) of the whole trajectory against the
sequence's ground truth (vio.eval.metrics: ground truth interpolated at the estimate's stamps,
Umeyama on all poses, as evo_ape --align). Our speed is data seconds / CPU seconds of the
whole run_sequence call (time.process_time, all threads of this process, OMP_NUM_THREADS=1).

The speed figure depends on the machine and on its load (other processes sharing the cores
and caches slow a CPU second down): compare it only with figures from the same box.
OpenVINS's CPU figure cannot be re-measured here; it is printed from the README, marked so.
Runs are kept in WORK/runs/TAG and reused unless --rerun (use a distinct --tag per code).
Writes OUT/side_by_side.json and OUT/side_by_side_td.png.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import json
import lzma
import os
import platform
import sys
import tarfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402

BENCH = Path("/work/shared/benchmarks")
TARBALL = BENCH / "openvins_udel_gore_td20.tar.xz"
SEQ_NAME = "ov_sim_udel_gore_td20"
TD_TRUE_S = 0.020
# OpenVINS's figures from shared/benchmarks/README.md (not re-measurable here)
README_OV = {"ate_se3_m": 0.063, "realtime_per_cpu_s": 8.9, "cpu_user_s": 19.1}


def unpack(work: Path) -> Path:
    """Extract the tarball into work once (a marker file says it finished)."""
    seq = work / SEQ_NAME
    marker = work / f".{SEQ_NAME}.unpacked"
    if marker.is_file() and (seq / "mav0" / "imu0" / "data.csv").is_file():
        return seq
    work.mkdir(parents=True, exist_ok=True)
    root = work.resolve()
    with tarfile.open(TARBALL, "r:xz") as tf:
        members = tf.getmembers()
        for m in members:
            dest = (root / m.name).resolve()
            if dest != root and root not in dest.parents:
                raise SystemExit(f"{TARBALL}: member {m.name!r} leaves {root}; refused")
            if m.issym() or m.islnk() or m.isdev():
                raise SystemExit(f"{TARBALL}: member {m.name!r} is a link or device; refused")
        tf.extractall(root, members=members, filter="data")
    marker.write_text(str(TARBALL) + "\n")
    return seq


def run_ours(seq: Path, run_dir: Path, rerun: bool, progress: bool, config=None) -> dict:
    """run_sequence once (or reuse run_dir); returns CPU/wall seconds of the call."""
    cpu_file = run_dir / "bench_cpu.json"
    if not rerun and cpu_file.is_file() and (run_dir / "td.csv").is_file():
        return dict(json.loads(cpu_file.read_text()), reused=True)
    from vio.pipeline import run_sequence
    c0, w0 = time.process_time(), time.perf_counter()
    run_sequence(str(seq), run_dir, config=config, td_mode="online", td_init_ms=0.0, progress=progress)
    t = {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0,
         "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    cpu_file.write_text(json.dumps(t, indent=2))
    return dict(t, reused=False)


def td_stats(t_s, err_ms, sig_ms, t_mid):
    """The td figures of one trace (times absolute, IMU clock, s; error and sigma in ms)."""
    second = t_s >= t_mid
    within = np.isfinite(sig_ms) & (np.abs(err_ms) <= 3.0 * sig_ms)
    return {"n_rows": int(t_s.size), "td_err_rms_2nd_half_ms": float(np.sqrt(np.mean(err_ms[second] ** 2))),
            "td_err_final_ms": float(err_ms[-1]), "td_sigma_final_ms": float(sig_ms[-1]),
            "within_3sigma_pct": float(100.0 * within.mean()),
            "within_3sigma_pct_2nd_half": float(100.0 * within[second].mean()),
            "td_err_max_abs_after_10s_ms": float(np.max(np.abs(err_ms[t_s >= t_s[0] + 10.0])))}


def ate_se3(traj: Path, gt, gt_csv: Path) -> dict:
    from vio.eval import metrics as M
    from vio.eval.tum import read_tum
    assoc = M.associate(read_tum(traj), gt)
    r = M.ate(assoc, "se3")
    res = {"ate_se3_m": float(np.sqrt(np.mean(r.trans_err_m ** 2))), "poses_used": int(len(assoc.est)),
           "poses_in_file": int(assoc.n_total), "poses_outside_gt": int(assoc.n_outside)}
    try:        # cross-check with evo (a test-only dependency): nearest stamps within 10 ms
        from evo.core import metrics as EM, sync
        from evo.tools import file_interface as F
        ref, est = sync.associate_trajectories(F.read_euroc_csv_trajectory(str(gt_csv)),
                                               F.read_tum_trajectory_file(str(traj)), max_diff=0.01)
        est.align(ref, correct_scale=False)
        ape = EM.APE(EM.PoseRelation.translation_part)
        ape.process_data((ref, est))
        res["ate_se3_m_evo"] = float(ape.get_statistic(EM.StatisticsType.rmse))
    except ImportError:
        res["ate_se3_m_evo"] = None
    return res


def xz_to(src: Path, dst: Path) -> Path:
    if not dst.is_file():
        dst.write_bytes(lzma.decompress(src.read_bytes()))
    return dst


def plot(path: Path, traces, t0):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 1, figsize=(11, 7.5), sharex=True)
    for ax, zoom in zip(axes, (False, True)):
        for (name, t, e, s), c in zip(traces, ("tab:blue", "tab:red")):
            x = t - t0
            ax.fill_between(x, e - 3 * s, e + 3 * s, color=c, alpha=0.18, lw=0, label=f"{name} ±3σ")
            ax.plot(x, e, color=c, lw=1.0, label=f"{name} td error")
        ax.axhline(0.0, color="k", lw=0.6)
        if zoom:
            ax.set_ylim(-0.25, 0.25)
            ax.set_title("zoom: ±0.25 ms (linear)")
        else:
            ax.set_yscale("symlog", linthresh=0.01)
            ax.set_title("td_est − 20 ms (symlog, linear within ±0.01 ms)")
        ax.set_ylabel("td error [ms]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time since the first ground-truth pose [s]")
    fig.suptitle("td error = td_est - 20 ms; t_imu = t_cam + td, true td = +20 ms (camera stamps 20 ms "
                 "early); an error > 0 reads the camera as earlier than it is", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/ov_bench"), help="cache: sequence and runs")
    ap.add_argument("--out", type=Path, default=None, help="figures (default WORK/out)")
    ap.add_argument("--tag", default="default", help="run dir name under WORK/runs (one per code)")
    ap.add_argument("--rerun", action="store_true", help="run again even if WORK/runs/TAG exists")
    ap.add_argument("--progress", action="store_true", help="show the run's progress bar")
    ap.add_argument("--config", default=None, help="YAML overlaid on the default config (give it its own --tag)")
    a = ap.parse_args()
    out = a.out or a.work / "out"
    out.mkdir(parents=True, exist_ok=True)
    import vio
    from vio.eval.cli_eval import load_reference

    seq = unpack(a.work)
    run_dir = a.work / "runs" / a.tag
    timing = run_ours(seq, run_dir, a.rerun, a.progress, a.config)
    summary = json.loads((run_dir / "summary.json").read_text())
    gt_csv = seq / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    gt = load_reference(gt_csv).gt
    t_mid = 0.5 * (gt.t_s[0] + gt.t_s[-1])
    data_s = float(gt.t_s[-1] - gt.t_s[0])

    # ours: td.csv columns t [s] (IMU clock), td [s], sigma [s], excitation, status
    d = np.genfromtxt(run_dir / "td.csv", delimiter=",", comments="#", usecols=(0, 1, 2))
    ours_t, ours_e, ours_s = d[:, 0], (d[:, 1] - TD_TRUE_S) * 1e3, d[:, 2] * 1e3
    ours = {"name": "this project", **td_stats(ours_t, ours_e, ours_s, t_mid),
            **ate_se3(run_dir / "trajectory.tum", gt, gt_csv), "cpu_s": timing["cpu_s"], "wall_s": timing["wall_s"],
            "run_reused": timing["reused"], "data_s": data_s, "realtime_per_cpu_s": data_s / timing["cpu_s"],
            "td_rows_start_s": float(ours_t[0] - gt.t_s[0])}
    for k in ("initialisation", "init_time_s", "init_decided_at_s", "status_counts", "counters",
              "reinitialisations", "stage_times_s", "td_final_words", "duration_s", "frames", "complete"):
        ours[k] = summary.get(k)

    # OpenVINS: t [s] (IMU clock), td, sigma, td_err [ms], t_cam [s]
    o = np.loadtxt(lzma.open(BENCH / "openvins_mono_td.csv.xz", "rt"), delimiter=",", comments="#")
    ov = {"name": "OpenVINS mono", **td_stats(o[:, 0], o[:, 3], o[:, 2], t_mid),
          **ate_se3(xz_to(BENCH / "openvins_mono_trajectory.tum.xz", a.work / "openvins_mono_trajectory.tum"), gt, gt_csv),
          "ate_se3_m_readme": README_OV["ate_se3_m"], "realtime_per_cpu_s_readme": README_OV["realtime_per_cpu_s"],
          "cpu_user_s_readme": README_OV["cpu_user_s"], "start": "true state (README)"}

    try:
        gtsam_v = importlib.metadata.version("gtsam")
    except importlib.metadata.PackageNotFoundError:
        gtsam_v = "?"
    machine = platform.processor() or platform.machine()
    head = (f"machine {machine} ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}), Python "
            f"{platform.python_version()}, gtsam {gtsam_v}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}; "
            f"td: t_imu = t_cam + td, true td = +20 ms (camera stamps 20 ms early), error = td_est - 20 ms")
    cols = ("", "td err RMS 2nd half [ms]", "final td err (sigma) [ms]", "|err|<=3sigma [%]", "ATE SE3 [m]",
            "real time / CPU-s")
    rows = [("OpenVINS mono", f"{ov['td_err_rms_2nd_half_ms']:.4f}",
             f"{ov['td_err_final_ms']:+.4f} ({ov['td_sigma_final_ms']:.4f})",
             f"{ov['within_3sigma_pct']:.1f} of {ov['n_rows']} updates", f"{ov['ate_se3_m']:.4f}",
             f"{README_OV['realtime_per_cpu_s']:.1f}x (README)"),
            ("this project", f"{ours['td_err_rms_2nd_half_ms']:.4f}",
             f"{ours['td_err_final_ms']:+.4f} ({ours['td_sigma_final_ms']:.4f})",
             f"{ours['within_3sigma_pct']:.1f} of {ours['n_rows']} frames", f"{ours['ate_se3_m']:.4f}",
             f"{ours['realtime_per_cpu_s']:.1f}x")]
    w = [max(len(r[i]) for r in rows + [cols]) for i in range(len(cols))]
    print(head)
    print(f"code: {Path(vio.__file__).parent}   run: {run_dir}{' (reused)' if timing['reused'] else ''}")
    for r in [cols] + rows:
        print("  ".join(s.ljust(w[i]) if i == 0 else s.rjust(w[i]) for i, s in enumerate(r)))
    print(f"ours: {data_s:.1f} s of data, CPU {timing['cpu_s']:.1f} s, wall {timing['wall_s']:.1f} s "
          f"({data_s / timing['wall_s']:.1f}x real time wall); init {ours['initialisation']} at "
          f"{ours['init_time_s']} s (decided at {ours['init_decided_at_s']} s), td rows from "
          f"{ours['td_rows_start_s']:.2f} s; OpenVINS ATE {ov['ate_se3_m']:.4f} m here vs "
          f"{README_OV['ate_se3_m']} m (README, evo_ape); evo_ape here: "
          f"OpenVINS {ov['ate_se3_m_evo']}, ours {ours['ate_se3_m_evo']}")
    print(f"ours: status {ours['status_counts']}; counters {ours['counters']}")

    res = {"header": head, "code": str(Path(vio.__file__).parent), "run_dir": str(run_dir),
           "sequence": str(seq), "td_true_ms": TD_TRUE_S * 1e3, "second_half_from_s": float(t_mid - gt.t_s[0]),
           "openvins": ov, "ours": ours}
    (out / "side_by_side.json").write_text(json.dumps(res, indent=2, default=float))
    plot(out / "side_by_side_td.png", [("OpenVINS", o[:, 0], o[:, 3], o[:, 2]),
                                       ("this project", ours_t, ours_e, ours_s)], gt.t_s[0])
    print(f"wrote {out / 'side_by_side.json'} and {out / 'side_by_side_td.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
