"""Ground truth for the real-data sequence: EuRoC V1_01_easy over the 30 s of gtsam's
eqvio_processed_30s.csv (vio convert eqvio), as a TUM file the evaluation reads
(``vio eval RUN --gt bench/data/V1_01_easy_gt_30s.tum``).

    python bench/euroc_v101_gt.py --source open_vins/ov_data/euroc_mav/V1_01_easy.csv
    python bench/euroc_v101_gt.py --source ... --out bench/data/V1_01_easy_gt_30s.tum --margin-s 0.1

Source: the public repository rpng/open_vins, ov_data/euroc_mav/V1_01_easy.csv (or the same
trajectory as V1_01_easy.txt, TUM with 5-decimal stamps; the .csv's integer-ns stamps are
preferred). That is OpenVINS's recomputed V1_01_easy ground truth (vicon2gt: Vicon and IMU
optimised in one graph, because EuRoC's original V1_01_easy orientation is inaccurate, see
open_vins docs/gs-datasets.dox), 20 Hz at the camera stamps: the IMU (body) frame in the Vicon
world frame, stamped in the IMU clock. EuRoC's original 200 Hz ground truth is
V1_01_easy_original.txt there; it starts 1.04 s after t0 and can be sliced with this script too.

The slice keeps [t0 - margin, t0 + duration + margin], t0 = the file's meta t0_abs (EuRoC stamp
1403715273.262142976 s), and copies the positions and quaternions verbatim (reordered to TUM's
qx qy qz qw); stamps are written from the integer ns as exact decimal seconds. Prints, and
asserts nothing.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from decimal import Decimal
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "data" / "V1_01_easy_gt_30s.tum"
SOURCE_CITE = ("rpng/open_vins (https://github.com/rpng/open_vins), file "
               "ov_data/euroc_mav/V1_01_easy.csv, blob 8063da27df1039f3f70f52e5e771672b27c0026a "
               "(last changed in commit cadf793463d728bfc5b015840a96c071f088066e, 2019-08-15; "
               "the same on master 6948812)")


def read_source(path: Path):
    """[(t_ns, [px, py, pz], [qx, qy, qz, qw]) as text] from an OpenVINS ground-truth file:
    '#time(ns),px,py,pz,qw,qx,qy,qz,...' (.csv) or TUM 'timestamp(s) tx ty tz qx qy qz qw'."""
    out = []
    for i, raw in enumerate(path.read_text().splitlines(), 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if "," in s:
            f = [x.strip() for x in s.split(",")]
            if len(f) < 8:
                sys.exit(f"{path}:{i}: expected at least 8 columns (time(ns),p,qw,qx,qy,qz)")
            t_ns = int(f[0])
            p, q = f[1:4], [f[5], f[6], f[7], f[4]]
        else:
            f = s.split()
            if len(f) != 8:
                sys.exit(f"{path}:{i}: expected 8 fields 'timestamp tx ty tz qx qy qz qw'")
            t_ns = int(Decimal(f[0]).scaleb(9))
            p, q = f[1:4], f[4:8]
        out.append((t_ns, p, q))
    return out


def t0_ns_from_eqvio() -> int:
    from vio.datasets.eqvio import read_eqvio, stamp_text_to_ns
    return stamp_text_to_ns(read_eqvio().meta["t0_abs"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source", required=True, type=Path,
                    help="open_vins ov_data/euroc_mav/V1_01_easy.csv (or .txt)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--t0", type=str, default=None,
                    help="start, seconds (default: t0_abs of gtsam's eqvio_processed_30s.csv)")
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument("--margin-s", type=float, default=0.1,
                    help="extra ground truth kept before and after the span (interpolation)")
    a = ap.parse_args(argv)

    t0 = int(Decimal(a.t0).scaleb(9)) if a.t0 else t0_ns_from_eqvio()
    lo = t0 - int(a.margin_s * 1e9)
    hi = t0 + int((a.duration_s + a.margin_s) * 1e9)
    rows = [r for r in read_source(a.source) if lo <= r[0] <= hi]
    if not rows:
        sys.exit(f"{a.source}: no ground truth in [{lo}, {hi}] ns")
    sha = hashlib.sha256(a.source.read_bytes()).hexdigest()
    t_first, t_last = rows[0][0], rows[-1][0]

    def sec(t_ns: int) -> str:
        return f"{t_ns // 10**9}.{t_ns % 10**9:09d}"

    header = [
        "EuRoC MAV V1_01_easy ground truth, the 30 s of gtsam's eqvio_processed_30s.csv",
        f"source: {SOURCE_CITE}",
        f"source file {a.source.name}, sha256 {sha}",
        "OpenVINS's recomputed (vicon2gt) V1_01_easy ground truth: IMU (body) frame in the",
        "Vicon world frame, IMU clock, 20 Hz at the camera stamps",
        f"slice: t0_abs {sec(t0)} s - {a.margin_s:g} s .. + {a.duration_s:g} s + "
        f"{a.margin_s:g} s; {len(rows)} poses {sec(t_first)} .. {sec(t_last)}",
        "written by bench/euroc_v101_gt.py (values copied verbatim, quaternion reordered)",
        "timestamp tx ty tz qx qy qz qw",
    ]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w", newline="\n") as fh:
        fh.writelines(f"# {h}\n" for h in header)
        for t_ns, p, q in rows:
            fh.write(f"{sec(t_ns)} {' '.join(p)} {' '.join(q)}\n")
    size = a.out.stat().st_size
    print(f"wrote {a.out}: {len(rows)} poses, {(t_last - t_first) * 1e-9:.2f} s "
          f"({t_first * 1e-9:.6f} .. {t_last * 1e-9:.6f}), {size / 1e3:.1f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
