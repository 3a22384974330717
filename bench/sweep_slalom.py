"""Benchmark (not a test): the closing figures of issue 5.

1. `vio sweep` on the slalom route at 0.8/1.4/2.2/3.4/5.0 m/s with an injected td = -12 ms
   (camera stamps 12 ms late), td fixed at 0 and td online (from 0): per mode, the runs'
   mean ATE against their mean ground-truth speed, fitted e = m*v + b. With td fixed at 0
   the slope m should be of the order of 12 ms; online it should collapse toward zero.
2. One `vio compare` table on the 2.2 m/s sequence of the sweep.

Prints the tables and a closing paragraph; figures: OUT/sweep.png, OUT/compare/compare.png.
Usage: python bench/sweep_slalom.py [--out bench_out/sweep_slalom] [--workers 2] [--duration 30]
A rerun resumes the sweep (cells already in OUT/results.jsonl are not run again).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from vio.datasets.timefmt import td_words
from vio.eval.compare import compare
from vio.eval.sweep import make_grid, run_sweep
from vio.pipeline import run_sequence


def geometric_ceiling(out: Path, cells, td_s: float) -> dict:
    """The slope a pure time shift would give: each sweep sequence's ground truth, shifted by
    td (the estimate shows the truth of |td| earlier), evaluated exactly like the runs."""
    import numpy as np
    from vio.datasets.io import load_sequence
    from vio.eval import metrics as M
    v, e = [], []
    for seq in sorted({c["seq"] for c in cells}):
        s = load_sequence(out / "seqs" / seq)
        gt = M.poses_from_groundtruth(s.gt)
        lag = abs(td_s)
        t = s.frames.t_ns.astype(float) * 1e-9 + td_s          # frame instants in the IMU clock
        t = t[(t - lag >= gt.t_s[0]) & (t <= gt.t_s[-1])]
        sh = M.interpolate_poses(gt, t - lag)
        d = M.evaluate(M.Poses(t, sh.p, sh.q), gt).to_dict()
        v.append(d["speed_mean_mps"])
        e.append(d["ate_mean_m"])
    return M.fit_error_vs_speed(np.array(v), np.array(e))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="bench_out/sweep_slalom")
    ap.add_argument("--speeds", default="0.8,1.4,2.2,3.4,5.0", help="m/s")
    ap.add_argument("--td-ms", type=float, default=-12.0, help="injected td [ms]")
    ap.add_argument("--duration", type=float, default=30.0, help="s")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--compare-speed", type=float, default=2.2, help="m/s of the sequence used for the compare table")
    a = ap.parse_args()
    out = Path(a.out)
    speeds = [float(x) for x in a.speeds.split(",")]
    t0 = time.time()
    cells = make_grid(["slalom"], speeds, [a.td_ms], ["fixed", "online"], duration=a.duration, td_init_ms=0.0)
    agg = run_sweep(cells, out, scheduler=a.scheduler, workers=a.workers, run_sequence=run_sequence)
    print(agg["table"])
    print(f"sweep wall time {time.time() - t0:.0f} s, figure {out / 'sweep.png'}\n")

    # the compare table on one sequence of the sweep (already simulated)
    seq = next(out / "seqs" / c["seq"] for c in cells if abs(c["speed_mps"] - a.compare_speed) < 1e-9)
    res = compare(seq, out / "compare", td_init_ms=0.0, run_fn=run_sequence)
    print(res["table"])
    print(f"figure {out / 'compare' / 'compare.png'}\n")

    g = {x["mode"]: x for x in agg["groups"]}
    inj = abs(a.td_ms) * 1e-3
    ceiling = geometric_ceiling(out, cells, a.td_ms * 1e-3)
    print(f"geometric ceiling (truth shifted by exactly {a.td_ms:+g} ms, SE3-aligned, same sequences): "
          f"slope {ceiling['slope_s'] * 1e3:.2f} ms, intercept {ceiling['intercept_m'] * 1e3:.2f} mm, r2 {ceiling['r2']:.3f}")
    lines = [f"Closing note (slalom, {', '.join(f'{v:g}' for v in speeds)} m/s, injected {td_words(a.td_ms * 1e-3)}):"]
    for mode in ("fixed", "online"):
        f = g.get(mode, {}).get("fit_ate_mean", {})
        if f.get("slope_s") is None:
            lines.append(f"  td {mode}: no fit ({f.get('reason', 'no runs')})")
            continue
        lines.append(f"  td {mode}: slope {f['slope_s'] * 1e3:.2f} ms ({f['slope_s'] / inj * 100:.0f} % of the injected "
                     f"{inj * 1e3:.0f} ms), intercept {f['intercept_m'] * 1e3:.1f} mm, r2 {f['r2']:.3f}")
    fs = g.get("fixed", {}).get("fit_ate_mean", {}).get("slope_s")
    if fs is not None and ceiling.get("slope_s"):
        lines.append(f"  A perfect estimator whose poses were exactly {inj * 1e3:.0f} ms late would show a slope of "
                     f"{ceiling['slope_s'] * 1e3:.2f} ms on these sequences (SE3 alignment absorbs the rest of v*td); "
                     f"the fixed-td run reaches {fs / ceiling['slope_s'] * 100:.0f} % of that ceiling.")
    if fs is not None and fs < inj:
        lines.append("  The fixed-td slope is below the injected offset: only the visual share of the pose "
                     "correction carries the stamp error (the IMU propagates on the right clock), and the SE3 "
                     "alignment absorbs the part of v*td that is a rigid motion of the whole run.")
    elif fs is not None:
        lines.append("  The fixed-td slope exceeds the injected offset: the wrong stamps also bias velocity and "
                     "IMU biases, so the error grows faster than v*td alone.")
    print("\n".join(lines))
    (out / "closing_note.json").write_text(json.dumps({"lines": lines, "ceiling": ceiling, "sweep": str(out / "sweep.json"),
                                                        "compare": str(out / "compare" / "compare.json")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
