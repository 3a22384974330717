"""The td report of a run: read RUN/td.csv, summarise the estimate (final value, sigma, how
long it was held), relate td to the exposure time when the sequence has cam0/exposure.csv
(least-squares slope and Pearson correlation rho), and draw the two td figures.

Sign convention: t_imu = t_cam + td; a camera whose stamps are late has a negative td.
Must not evaluate trajectories or run the estimator.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from vio.errors import SequenceError, VioError

from vio.datasets.timefmt import td_words

STATUSES = ("estimating", "held", "fixed", "step")   # step: a clock step was detected there
_SPLIT = re.compile(r"\s*,\s*")


@dataclass
class TdSeries:
    t_s: np.ndarray          # (N,) frame time, seconds (IMU clock)
    td_s: np.ndarray         # (N,) td estimate after that frame, seconds
    sigma_s: np.ndarray      # (N,) its one-sigma, seconds
    excitation: np.ndarray   # (N,) the estimator's excitation measure
    status: np.ndarray       # (N,) str: estimating | held | fixed | step

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def read_td_csv(path: str | Path) -> TdSeries:
    """RUN/td.csv: '#t [s],td [s],sigma [s],excitation,status'. Comments and spaces after
    commas are fine; a wrong field count, a non-number or an unknown status is an error."""
    path = Path(path)
    if not path.is_file():
        raise VioError(f"{path}: no such file")
    cols = [[], [], [], [], []]
    with open(path, "r", encoding="utf-8", newline=None) as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            f = _SPLIT.split(s)
            if len(f) != 5:
                raise SequenceError(path, lineno, f"expected 5 fields 't,td,sigma,excitation,status', found {len(f)}")
            try:
                nums = [float(x) for x in f[:4]]
            except ValueError:
                raise SequenceError(path, lineno, f"not a number in {s!r}") from None
            if f[4] not in STATUSES:
                raise SequenceError(path, lineno, f"status {f[4]!r} is not one of {', '.join(STATUSES)}")
            for c, v in zip(cols, nums + [f[4]]):
                c.append(v)
    if not cols[0]:
        raise SequenceError(path, None, "no rows")
    t = np.array(cols[0])
    # t is the frame's instant in the IMU clock (t_cam + td at that frame): while td converges
    # by more than a frame period between frames (a 150 ms offset found from 0) it may step
    # back; the camera stamps t - td must increase
    tc = t - np.array(cols[1])
    if np.any(np.diff(tc) <= 0):
        k = int(np.nonzero(np.diff(tc) <= 0)[0][0])
        raise SequenceError(path, None, f"frame times (t - td: camera stamps) do not increase "
                                        f"(row {k + 2} of the data)")
    return TdSeries(t, np.array(cols[1]), np.array(cols[2]), np.array(cols[3]), np.array(cols[4], dtype=object))


def held_intervals(series: TdSeries) -> list[tuple[float, float]]:
    """[(t_start, t_end), ...] of consecutive 'held' rows (for shading)."""
    held = series.status == "held"
    out, start = [], None
    for k, h in enumerate(held):
        if h and start is None:
            start = k
        elif not h and start is not None:
            out.append((float(series.t_s[start]), float(series.t_s[k])))   # shade up to the next row
            start = None
    if start is not None:
        out.append((float(series.t_s[start]), float(series.t_s[-1])))
    return out


def td_summary(series: TdSeries) -> dict:
    st = series.status
    est = st == "estimating"
    d = {"td_final_s": float(series.td_s[-1]), "td_sigma_final_s": float(series.sigma_s[-1]),
         "words": td_words(float(series.td_s[-1]), float(series.sigma_s[-1])),
         "n_rows": len(series), "n_estimating": int(est.sum()), "n_held": int((st == "held").sum()),
         "n_fixed": int((st == "fixed").sum()), "held_fraction": float(np.mean(st == "held")),
         "held_intervals_s": held_intervals(series),
         "clock_steps_t_s": [float(t) for t in series.t_s[st == "step"]]}
    if est.any():
        d["td_mean_estimating_s"] = float(np.mean(series.td_s[est]))
        tail = series.td_s[est][-max(1, int(est.sum()) // 4):]
        d["td_last_quarter_mean_s"] = float(np.mean(tail))
        d["td_last_quarter_std_s"] = float(np.std(tail))
    return d


def match_exposure(series: TdSeries, frame_t_ns: np.ndarray, exposure_ns: np.ndarray):
    """Pair td rows with the frame they were computed for. td.csv stamps may be camera
    stamps or camera stamps moved into the IMU clock (t_cam + td); both readings are tried and
    the one that matches frames more closely is kept. A row pairs with the nearest frame
    stamp only within a quarter of the frame period (frames are discrete events, not a
    trajectory to interpolate). Returns (row_index, exposure_s)."""
    ft = np.asarray(frame_t_ns, dtype=np.int64)
    ex = np.asarray(exposure_ns, dtype=float) * 1e-9
    if ft.size < 2:
        return np.array([], int), np.array([])
    t0 = ft[0]
    fs = (ft - t0).astype(float) * 1e-9
    period = float(np.median(np.diff(fs)))
    best = None
    for cand in (series.t_s, series.t_s - series.td_s):
        c = cand - t0 * 1e-9
        j = np.clip(np.searchsorted(fs, c), 1, len(fs) - 1)
        j = np.where(np.abs(fs[j - 1] - c) < np.abs(fs[j] - c), j - 1, j)
        dt = np.abs(fs[j] - c)
        score = float(np.median(dt))
        if best is None or score < best[0]:
            best = (score, j, dt)
    _, j, dt = best
    ok = dt < 0.25 * period
    return np.nonzero(ok)[0], ex[j[ok]]


def exposure_rows(series: TdSeries, frame_t_ns, exposure_ns):
    """(rows, exposure_s, used): td rows matched to a frame, their exposure, and which of them
    enter the fit: 'estimating' rows past the convergence transient (sigma at most twice the
    median sigma of the last half of the estimating rows); all matched rows when fewer than 3
    qualify (e.g. a fixed-td run)."""
    rows, ex = match_exposure(series, frame_t_ns, exposure_ns)
    est = series.status[rows] == "estimating"
    used = est.copy()
    if est.sum() >= 3:
        sig = series.sigma_s[rows][est]
        ref = float(np.median(sig[len(sig) // 2:]))
        used = est & (series.sigma_s[rows] <= 2.0 * ref)
    if used.sum() < 3:
        used = np.ones(rows.size, bool)
    return rows, ex, used


def td_vs_exposure(series: TdSeries, frame_t_ns, exposure_ns) -> dict:
    """Fit td = td0 + k * exposure over the converged 'estimating' rows (exposure_rows):
    k (slope, s of td per s of exposure), td0, Pearson rho, n. Nulls when exposure is constant."""
    rows, ex, used = exposure_rows(series, frame_t_ns, exposure_ns)
    rows, ex = rows[used], ex[used]
    td = series.td_s[rows]
    out = {"n": int(rows.size), "slope": None, "intercept_s": None, "rho": None,
           "exposure_range_s": [float(ex.min()), float(ex.max())] if ex.size else None}
    if rows.size < 3 or np.ptp(ex) <= 0:
        out["reason"] = "exposure does not vary over the matched frames" if rows.size >= 3 else "fewer than 3 frames matched"
        return out
    lr = stats.linregress(ex, td)
    out.update({"slope": float(lr.slope), "intercept_s": float(lr.intercept),
                "rho": float(lr.rvalue) if np.ptp(td) > 0 else 0.0})
    return out


def td_report(run_dir: str | Path, frame_t_ns=None, exposure_ns=None, plots: bool = True) -> dict | None:
    """Summary (and figures td_over_time.png, td_vs_exposure.png) for RUN/td.csv; None when
    the run has no td.csv."""
    run_dir = Path(run_dir)
    p = run_dir / "td.csv"
    if not p.is_file():
        return None
    s = read_td_csv(p)
    rep = td_summary(s)
    if exposure_ns is not None and frame_t_ns is not None:
        rep["vs_exposure"] = td_vs_exposure(s, frame_t_ns, exposure_ns)
    if plots:
        from vio.eval import plots as P
        P.plot_td_over_time([(run_dir.name or "run", s)], run_dir / "td_over_time.png")
        rep["figures"] = ["td_over_time.png"]
        if "vs_exposure" in rep:
            rows, ex, used = exposure_rows(s, frame_t_ns, exposure_ns)
            P.plot_td_vs_exposure(ex, s.td_s[rows], used, rep["vs_exposure"], run_dir / "td_vs_exposure.png")
            rep["figures"].append("td_vs_exposure.png")
    return rep
