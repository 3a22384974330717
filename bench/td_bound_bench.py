"""Where a sliding window loses td information: the Cramer-Rao bound of td (vio.eval.td_bound)
of one of init_bench's sequences, for the batch of every frame and whole tracks and for the
same batch restricted as the window is - keyframes only (every k-th frame), tracks cut into
independent landmarks every T seconds (the window's chunks), and both. Optionally the bound
on OpenVINS's sequence after 30 / 60 / 120 s. Nothing asserted.

    OMP_NUM_THREADS=1 python bench/td_bound_bench.py [--case slalom_1.0] [--seed 0]
        [--out /tmp/init_bench] [--strides 1,2,3,6] [--cuts 0,3.5,7,14] [--openvins]

Sequences are simulated as init_bench does (30 s, no still start, td = -12 ms: camera stamps
12 ms late) and reused from --out. Measured (2-core EPYC, slalom 1.0 m/s seed 0, 1 px):
every frame, whole tracks 0.42 ms; every 6th frame 0.55; 3.5 s chunks 0.67; both 1.31
(the run: 1.05); every 6th frame with 7 / 14 s chunks 0.80 / 0.63.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from init_bench import CASES, TD_MS, simulated  # noqa: E402
from vio.configs.loader import load_config  # noqa: E402
from vio.datasets.io import load_sequence  # noqa: E402
from vio.eval.td_bound import td_bound  # noqa: E402

OV_SEQ = Path("/tmp/ov_bench/ov_sim_udel_gore_td20")     # bench/openvins_side_by_side.py unpacks it


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="slalom_1.0", choices=sorted(CASES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/init_bench")
    ap.add_argument("--strides", default="1,6")
    ap.add_argument("--cuts", default="0,3.5", help="chunk lengths [s] (0: whole tracks)")
    ap.add_argument("--openvins", action="store_true", help=f"also OpenVINS's sequence at 30/60/120 s ({OV_SEQ})")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    seq, err = simulated(a.case, a.seed, out, 30.0)
    if err:
        sys.exit(err)
    cfg = load_config(None)
    print(f"{a.case} seed {a.seed}: td = {TD_MS:g} ms (t_imu = t_cam + td: camera stamps {-TD_MS:g} ms late), "
          f"{cfg['vision']['pixel_sigma_px']:g} px")
    print(f"{'frames':>14s} {'tracks':>14s} {'bound [ms]':>11s} {'batch err':>10s} {'landmarks':>10s} {'CPU [s]':>8s}")
    for k in [int(x) for x in a.strides.split(",")]:
        for c in [float(x) for x in a.cuts.split(",")]:
            t = time.process_time()
            r = td_bound(load_sequence(seq, repair=True), cfg, TD_MS * 1e-3, frame_stride=k,
                         track_cut_s=c or None)
            print(f"{'every' if k == 1 else f'every {k}th':>14s} {'whole' if not c else f'cut {c:g} s':>14s} "
                  f"{r['sigma_td_bound_s'] * 1e3:11.3f} {r['td_batch_error_s'] * 1e3:+10.3f} "
                  f"{r['tracks_used']:10d} {time.process_time() - t:8.1f}", flush=True)
    if a.openvins:
        if not OV_SEQ.is_dir():
            sys.exit(f"{OV_SEQ}: run bench/openvins_side_by_side.py first (it unpacks the sequence)")
        for span in (30.0, 60.0, 120.0):
            t = time.process_time()
            r = td_bound(load_sequence(OV_SEQ, repair=True), cfg, 0.020, span_s=span)
            print(f"OpenVINS's sequence, first {span:g} s: bound {r['sigma_td_bound_s'] * 1e3:.4f} ms "
                  f"(batch err {r['td_batch_error_s'] * 1e3:+.4f} ms), CPU {time.process_time() - t:.0f} s", flush=True)


if __name__ == "__main__":
    main()
