"""vio calib-td SEQ: offline camera-IMU time offset td by cross-correlating the gyro rate with
the camera's frame-to-frame rotation rate, with a gate that refuses when the motion does not
pin td down (exit status 2, td_s null) instead of printing a confident wrong number.

Exit status: 0 a value was returned, 2 the gate refused. `--json` prints exactly one JSON
object {"td_s", "rho", "prominence", "refused", "reason", ...} on stdout.
This module only parses arguments, calls vio.calib.td_calib and prints.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from vio.errors import VioError

EXIT_OK, EXIT_REFUSED = 0, 2


def add_arguments(p) -> None:
    p.add_argument("seq", metavar="SEQ", help="sequence folder (EuRoC layout, see FORMATS.md)")
    p.add_argument("--max-lag-ms", type=float, default=100.0,
                   help="search td in -MAX..+MAX milliseconds (default 100)")
    p.add_argument("--grid-hz", type=float, default=None,
                   help="common resampling grid in Hz (default: the IMU rate)")
    p.add_argument("--signal", choices=("auto", "norm", "best_axis"), default="auto",
                   help="correlate |omega| (norm), the best-excited body axis, or both and keep "
                        "the sharper (auto, default)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="write the correlation against lag to this PNG (and the result as JSON beside it)")


def _load(path: str):
    from vio.datasets.io import load_sequence  # lazy: keeps `vio --help` fast
    if not Path(path).exists():
        raise VioError(f"{path}: no such sequence folder")
    return load_sequence(path)


def _text(res, seq_name: str) -> str:
    from vio.datasets.timefmt import td_words
    lines = []
    if res.refused:
        lines.append(f"calib-td {seq_name}: REFUSED, no td returned: {res.reason}")
        if res.td_candidate_s is not None:
            lines.append(f"  (the untrusted peak was at {res.td_candidate_s * 1e3:+.2f} ms; "
                         f"rho {res.rho:.2f}, prominence {res.prominence:.3f})")
    else:
        lines.append(f"calib-td {seq_name}: {td_words(res.td_s, res.td_sigma_s)}")
        axis = f" (body axis {'xyz'[res.axis]})" if res.axis is not None else ""
        lines.append(f"  rho {res.rho:.3f}, prominence {res.prominence:.3f}, margin {res.margin:.3f}, "
                     f"peak width {res.width_ms:.0f} ms, signal {res.signal}{axis}; "
                     f"integer-lag peak alone {res.td_integer_s * 1e3:+.2f} ms")
    if res.n_frame_pairs:
        lines.append(f"  searched +-{res.max_lag_ms:g} ms on a {res.grid_hz:g} Hz grid over {res.overlap_s:.1f} s "
                     f"({res.n_camera_rates} of {res.n_frame_pairs} frame pairs gave a camera rotation)")
    lines.append("  sign convention: t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms)")
    return "\n".join(lines)


def write_plot(res, png: str | Path) -> None:
    """Correlation against lag with the chosen peak, plus the result JSON next to the PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from vio.datasets.timefmt import td_words
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if res.ncc.size:
        # x axis in td (= -lag): the peak sits at the offset that is reported
        ax.plot(-res.lags_s * 1e3, res.ncc, "-", lw=1.2, label=f"NCC ({res.signal})")
        if res.td_candidate_s is not None:
            ax.axvline(res.td_candidate_s * 1e3, color="r" if res.refused else "g", ls="--",
                       label=("refused peak " if res.refused else "") + td_words(res.td_candidate_s))
    ax.set_xlabel("td [ms]  (t_imu = t_cam + td)")
    ax.set_ylabel("normalised cross-correlation")
    ax.set_title("calib-td: " + ("REFUSED" if res.refused else td_words(res.td_s)), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    png.with_suffix(".json").write_text(json.dumps(res.to_dict(), indent=2) + "\n")


def run(seq, args) -> int:
    """Calibrate an already loaded Sequence with the parsed options and print (testable)."""
    from .td_calib import calibrate_td
    res = calibrate_td(seq, max_lag_ms=args.max_lag_ms, grid_hz=args.grid_hz, signal=args.signal,
                       progress=not args.json and sys.stderr.isatty())
    if args.plot:
        write_plot(res, args.plot)
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        print(_text(res, getattr(seq, "name", "") or str(args.seq)))
    return EXIT_REFUSED if res.refused else EXIT_OK


def main(args) -> int:
    return run(_load(args.seq), args)
