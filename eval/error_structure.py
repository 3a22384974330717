"""What the error that a fix left behind looks like, and which part of the model it points at.

When adding a model lowers the ATE by less than half (issue 15: `time_offset` recovered td to
+7.95 +- 0.09 ms on a figure-8 after an 8 s parked start, and ATE only fell 0.71 -> 0.60 m), the
remaining error has a structure that says where to look next. This module measures it on the
estimate paired with the ground truth (vio.eval.metrics does the pairing, the SE3/Sim3
Umeyama alignments, the error-against-speed fit and the pose-lag search; none of that is
re-implemented here):

  scale        ATE under SE3 and Sim3 and the Sim3 scale. A scale error of more than a few
               per cent that Sim3 removes points at the initialisation (scale, gravity) or an
               accelerometer bias.
  time         the SE3-aligned error vector r(t) = p_est(t) - p_gt(t), split at events: motion
               onsets and parks (found in the ground-truth speed) and any gaps, clock steps,
               (re-)initialisations passed in. Per segment the error growth |r(b) - r(a)| (m,
               summed over chunks of at most CHUNK_S so an error that goes out and comes back
               counts), and per event the share of the run's growth within its window and how
               concentrated it is (share / share of the time).
  speed        the existing fit e = m v + b on SE3 errors: the slope m is an unmodelled time
               offset (magnitude; |e| is a norm, so the sign comes from metrics.pose_lag),
               the intercept b a static geometric error. A static error that is a constant
               vector in the BODY frame is what a lever-arm error leaves (extrinsics); it is
               fitted together with a time shift, r = R_gt l + c - v lag, because a forward
               lever arm and a time offset look alike at constant speed.
  rotation     the SE3-aligned rotation error and its yaw trend (deg over the run).

`interpretation` is a ranked list of {points_at, because, size_m}: size_m is the error (m)
each finding accounts for, a rough common unit used only to rank; every `because` carries its
numbers. A clean estimate produces an empty list. Times in sentences are seconds from the
estimate's first paired pose (`time_origin_s`, IMU clock); dict times are in the IMU clock.

Sign convention: t_imu = t_cam + td. The pose estimated at IMU time t being the truth at
t - lag (metrics.pose_lag's lag > 0, the estimate lags) means td is too high by lag: the
correction is td_correction_s = -lag (camera stamps later than the td in use assumes).

`error_structure` is pure (arrays in, a dict out); `run_error_structure` reads a run
directory (and optionally the run before the fix) and must not write anything.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.eval import metrics as M

# ----------------------------------------------------------------------------- thresholds
# events found in the ground-truth speed
STILL_SPEED_MPS = 0.05      # [m/s] below this the body is parked: a walking-pace drift of a
                            # mocap marker is ~1 cm/s, a crawling platform already >= 0.1 m/s
PARK_MIN_S = 1.0            # [s] still at least this long is a park (shorter pauses are
                            # turn-arounds of a slalom, where the speed only touches zero)
SPEED_HALF_WINDOW_S = 0.1   # [s] speed from positions (GT without velocity): displacement over
                            # +-0.1 s, so 1 mm of mocap noise is ~7 mm/s, not 0.3 m/s at 200 Hz
# where the error grows
EVENT_WINDOW_S = 3.0        # [s] the window after an onset / point event / gap end in which its
                            # consequences are looked for: a VIO's velocity or scale transient
                            # after a bad initialisation or a gap settles within a few seconds
CHUNK_S = EVENT_WINDOW_S    # [s] long segments are cut into chunks no longer than an event
                            # window, so growth is measured at the same resolution everywhere
BOUNDARY_AVG_S = 0.25       # [s] r at a boundary = mean over +-0.25 s: pose noise does not add
                            # growth at every boundary (5 frames at 20 Hz)
GROWTH_MIN_M = 0.05         # [m] growth below 5 cm in one window is not a finding (a good VIO
                            # drifts that much over a few seconds anyway; diagnose's lever relevance)
SHARE_MIN = 0.25            # [-] an event window must hold a quarter of the run's error growth
CONCENTRATION_MIN = 2.0     # [-] ... and grow at least twice as fast as the run's average
POSE_GAP_MIN_S = 0.5        # [s] a hole in trajectory.tum longer than this is an event (pose gap:
                            # camera blackout or frames not estimated); one dropped frame is not
POSE_GAP_PERIODS = 5.0      # [-] ... and longer than 5 median pose periods (as the IMU gap rule)
# scale
SCALE_ERROR_PCT_MIN = 2.0   # [%] a monocular VIO's scale is good to ~1 %; above 2 % it is wrong
SIM3_GAIN_MIN = 0.25        # [-] Sim3 must remove at least a quarter of the SE3 ATE for the scale
                            # to be what the error is (issue 15: "Sim3 ATE much lower")
SCALE_SPAN_MIN_S = 10.0     # [s] the span after an event on which the scale is measured again must
                            # be this long: a few seconds of a figure-8 is an arc, its scale loose
# speed (same calibration as vio.eval.diagnose_checks: Z0 = 4 sigma, relevance 1 ms)
SLOPE_Z_MIN = 4.0           # [sigma] slope / its standard error
TIMING_RELEVANCE_S = 1.0e-3 # [s] a time offset under 1 ms is not worth a model
FIT_R2_MIN = 0.5            # [-] the line must explain half of the per-segment error variance
SPEED_SEGMENT_S = 2.0       # [s] the error-vs-speed windows, as `vio eval` (metrics.evaluate)
LAG_AGREE_FACTOR = 3.0      # [-] pose lag and slope must agree within this factor for the timing
                            # finding to be called a time offset (not just speed-correlated error)
LAG_GAIN_MIN = SIM3_GAIN_MIN  # [-] shifting the estimate by the pose lag must remove a quarter of
                            # its aligned RMSE (as Sim3 must for scale)
# static geometric error
INTERCEPT_MIN_M = 0.02      # [m] a static error above 2 cm (a clean run's intercept is the pose
                            # noise floor, ~1.6 sigma per axis of noise, i.e. millimetres)
INTERCEPT_Z_MIN = 4.0       # [sigma] intercept / its standard error
EXPLAIN_MIN = 0.25          # [-] in the fit r = R_gt l + c - v lag, the lever (or the lag) with the
                            # world offset alone must remove a quarter of the residual RMS ...
UNIQUE_MIN = 0.25           # [-] ... and either explain more than the other one alone, or remove a
                            # quarter beyond it (both present): a forward lever arm and a time
                            # shift look alike at constant speed, so each takes part of the other
BODY_FIXED_COND_MIN = 1e-3  # [-] below this singular-value ratio the attitude barely changes and a
                            # body-frame offset cannot be told from a world-frame one
# rotation
YAW_DRIFT_MIN_DEG = 1.0     # [deg] over the run: 1 deg at 5 m from the centre is ~9 cm
TREND_R2_MIN = 0.5          # [-] the yaw error must follow a line (a drift, not wobble)
ERROR_BIN_S = 1.0           # [s] resolution of the error-over-time series (for plots)

KIND_WORDS = {"motion_onset": "motion onset", "park": "park", "imu_gap": "IMU gap",
              "camera_blackout": "camera blackout", "pose_gap": "gap in the poses",
              "clock_step": "clock step", "initialisation": "initialisation",
              "reinitialisation": "re-initialisation"}
KIND_POINTS_AT = {"imu_gap": "imu gap", "camera_blackout": "camera blackout", "pose_gap": "camera blackout",
                  "clock_step": "clock step", "reinitialisation": "re-initialisation",
                  "initialisation": "initialisation"}


# ----------------------------------------------------------------------------- events
def _speed_at_gt(gt: M.Poses) -> np.ndarray:
    """Ground-truth speed at the GT stamps (see _gt_velocity)."""
    return np.linalg.norm(_gt_velocity(gt, gt.t_s), axis=1)


def motion_events(gt: M.Poses, t_first: float, t_last: float) -> list[dict]:
    """Parks (GT speed < STILL_SPEED_MPS for >= PARK_MIN_S) and motion onsets (the end of a
    park when motion follows), clipped to [t_first, t_last]."""
    speed = _speed_at_gt(gt)
    t = gt.t_s
    still = speed < STILL_SPEED_MPS
    out = []
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    for a, b in zip(starts, ends):
        ta, tb = max(t[a], t_first), min(t[b], t_last)
        if tb - ta < PARK_MIN_S:
            continue
        out.append({"kind": "park", "t_start_s": float(ta), "t_end_s": float(tb)})
        if b + 1 < t.size and t[b] < t_last:         # motion follows inside the estimate's span
            out.append({"kind": "motion_onset", "t_start_s": float(t[b]), "t_end_s": float(t[b])})
    return out


def _normalise_events(events) -> list[dict]:
    out = []
    for e in events or []:
        if isinstance(e, dict):
            a, b, kind = e["t_start_s"], e.get("t_end_s", e["t_start_s"]), e["kind"]
        else:
            if len(e) != 3:
                raise VioError(f"an event is (t_start_s, t_end_s, kind), got {e!r}")
            a, b, kind = e
        a, b = float(a), float(b)
        if not (math.isfinite(a) and math.isfinite(b)) or b < a:
            raise VioError(f"event {kind!r} has a bad interval [{a}, {b}] s")
        out.append({"kind": str(kind), "t_start_s": a, "t_end_s": b})
    return out


def _window(ev: dict) -> tuple[float, float]:
    """Where an event's consequences are looked for: a park is its own span; an onset, a point
    event or a gap: from its start to EVENT_WINDOW_S after its end."""
    if ev["kind"] == "park":
        return ev["t_start_s"], ev["t_end_s"]
    return ev["t_start_s"], ev["t_end_s"] + EVENT_WINDOW_S


# ----------------------------------------------------------------------------- growth
def _r_at(t: np.ndarray, r: np.ndarray, tb: float) -> np.ndarray:
    """The error vector at boundary tb: mean over +-BOUNDARY_AVG_S, else the nearest pose."""
    m = np.abs(t - tb) <= BOUNDARY_AVG_S
    if not m.any():
        m = np.zeros(t.size, bool)
        m[int(np.argmin(np.abs(t - tb)))] = True
    return r[m].mean(axis=0)


def _chunked(bounds: np.ndarray) -> np.ndarray:
    """Cut every interval of `bounds` into equal chunks no longer than CHUNK_S."""
    out = [bounds[0]]
    for a, b in zip(bounds[:-1], bounds[1:]):
        n = max(1, int(math.ceil((b - a) / CHUNK_S - 1e-9)))
        out.extend(a + (b - a) * np.arange(1, n) / n)
        out.append(b)                        # exactly: boundaries are looked up by value
    return np.asarray(out)


def _fmt_t(t_abs: float, t0: float) -> str:
    return f"t = {t_abs - t0:.1f} s"


def _gt_velocity(gt: M.Poses, t_q: np.ndarray) -> np.ndarray:
    """Ground-truth world velocity at t_q: interpolated gt.v when present, else the
    displacement over +-SPEED_HALF_WINDOW_S (robust to mocap position noise)."""
    t = gt.t_s
    if gt.v is not None:
        return np.column_stack([np.interp(t_q, t, gt.v[:, k]) for k in range(3)])
    lo = np.clip(t_q - SPEED_HALF_WINDOW_S, t[0], t[-1])
    hi = np.clip(t_q + SPEED_HALF_WINDOW_S, t[0], t[-1])
    p_lo = np.column_stack([np.interp(lo, t, gt.p[:, k]) for k in range(3)])
    p_hi = np.column_stack([np.interp(hi, t, gt.p[:, k]) for k in range(3)])
    return (p_hi - p_lo) / np.maximum(hi - lo, 1e-9)[:, None]


def body_and_lag_fit(r: np.ndarray, R_gt: np.ndarray, v: np.ndarray) -> dict:
    """Least squares r_i = R_i l + c - v_i lag on the aligned error vectors r (N,3): l a constant
    offset in the body frame (what a lever-arm error leaves), c one in the world, lag a time
    shift (est(t) = gt(t - lag) => r = -v lag to first order; same sign as metrics.pose_lag).
    A forward lever arm and a time shift look alike at constant speed, hence one fit; each
    term's `explained` share is what it removes with the world offset alone, its `unique` share
    what it removes beyond the other terms (fractions of |r|'s RMS). Nulls (with a reason) when
    the attitude barely changes (l not separable from c)."""
    n = r.shape[0]
    I = np.broadcast_to(np.eye(3), (n, 3, 3))
    cols = {"lever": R_gt, "world": I, "lag": -v[:, :, None]}
    rms_r = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    out = {"lever_m": None, "lever_norm_m": None, "lag_s": None, "explained": None, "lever_explained": None,
           "lag_explained": None, "lever_unique": None, "lag_unique": None}

    def solve(names):
        A = np.concatenate([cols[k] for k in names], axis=2).reshape(3 * n, -1)
        x, *_ = np.linalg.lstsq(A, r.reshape(-1), rcond=None)
        res = r.reshape(-1) - A @ x
        return x, float(np.sqrt(np.sum(res ** 2) / n)), A
    if rms_r <= 0:
        return {**out, "reason": "no error to fit"}
    x, rms_all, A = solve(["lever", "world", "lag"])
    sv = np.linalg.svd(A[:, :6], compute_uv=False)
    if sv[-1] / sv[0] < BODY_FIXED_COND_MIN:
        return {**out, "reason": "the attitude barely changes: a body-frame offset is not separable"}
    _, rms_no_lever, _ = solve(["world", "lag"])
    _, rms_no_lag, _ = solve(["lever", "world"])
    return {"lever_m": x[:3].tolist(), "lever_norm_m": float(np.linalg.norm(x[:3])), "lag_s": float(x[6]),
            "explained": 1.0 - rms_all / rms_r,
            "lever_explained": 1.0 - rms_no_lag / rms_r, "lag_explained": 1.0 - rms_no_lever / rms_r,
            "lever_unique": (rms_no_lever - rms_all) / rms_r, "lag_unique": (rms_no_lag - rms_all) / rms_r}


# ----------------------------------------------------------------------------- the analysis
def error_structure(est: M.Poses, gt: M.Poses, *, events=None, segment_s: float = SPEED_SEGMENT_S) -> dict:
    """The structure of est's error against gt (both metrics.Poses, same clock). `events`: extra
    (t_start_s, t_end_s, kind) intervals, kind one of imu_gap | camera_blackout | pose_gap |
    clock_step | initialisation | reinitialisation (or any other word); point events have
    t_start_s == t_end_s. Returns a JSON-serialisable dict:
      time_origin_s, duration_s, n_poses,
      ate_se3_m, ate_sim3_m, sim3_scale, scale_error_pct (> 0: the estimate is too large),
      sim3_gain (share of the SE3 ATE that Sim3 removes), scale_after_event (the same after the
      most notable event window, or None),
      events [{kind, t_start_s, t_end_s, window_s, growth_m, share, concentration}],
      segments [{t_start_s, t_end_s, label, growth_m, share, concentration, error_start_m,
      error_end_m}], error_growth_total_m, final_drift_m, grows_most {kind, t_s, growth_m, share,
      sentence}, error_over_time {bin_s, t_s, error_m},
      error_vs_speed (metrics.fit_error_vs_speed + segment_s), pose_lag (metrics.pose_lag),
      pose_lag_gain, td_correction_s, static_and_lag_fit (body_and_lag_fit),
      rotation {rmse_deg, yaw_drift_deg, yaw_rate_deg_per_min, yaw_r2},
      interpretation [{points_at, because, size_m[, t_s]}] ranked by size_m."""
    assoc = M.associate(est, gt)
    se3 = M.ate(assoc, "se3")
    try:
        sim3 = M.ate(assoc, "sim3")
    except VioError:
        sim3 = None
    t = assoc.est.t_s
    t0, t1 = float(t[0]), float(t[-1])
    duration = t1 - t0
    r = se3.est_aligned.p - assoc.gt.p          # world-frame error vector after SE3 alignment
    e = se3.trans_err_m
    ate_se3 = float(np.sqrt(np.mean(e ** 2)))
    out = {"time_origin_s": t0, "duration_s": duration, "n_poses": int(t.size), "ate_se3_m": ate_se3}

    # --- scale
    if sim3 is not None:
        s = float(sim3.alignment.s)
        ate_sim3 = float(np.sqrt(np.mean(sim3.trans_err_m ** 2)))
        out.update(ate_sim3_m=ate_sim3, sim3_scale=s,
                   # Sim3 scales the estimate by s onto the truth: the estimate is 1/s too large
                   scale_error_pct=(1.0 / s - 1.0) * 100.0,
                   sim3_gain=(1.0 - ate_sim3 / ate_se3) if ate_se3 > 0 else 0.0)
    else:
        out.update(ate_sim3_m=None, sim3_scale=None, scale_error_pct=None, sim3_gain=None)

    # --- events and segments
    evs = motion_events(gt, t0, t1) + _normalise_events(events)
    evs = [ev for ev in evs if ev["t_end_s"] >= t0 and ev["t_start_s"] <= t1]
    for ev in evs:
        a, b = _window(ev)
        ev["window_s"] = [max(a, t0), min(b, t1)]
    bounds = {t0, t1}
    for ev in evs:
        for x in (ev["t_start_s"], ev["t_end_s"], *ev["window_s"]):
            if t0 < x < t1:
                bounds.add(float(x))
    bounds = np.array(sorted(bounds))
    fine = _chunked(bounds)
    rb = np.array([_r_at(t, r, x) for x in fine])
    eb = np.linalg.norm(rb, axis=1)
    step = np.linalg.norm(np.diff(rb, axis=0), axis=1)        # growth per chunk
    total = float(step.sum())
    cum = np.concatenate([[0.0], np.cumsum(step)])

    def growth(a: float, b: float) -> float:
        ia, ib = np.searchsorted(fine, [a, b])      # a and b are elements of `fine`
        return float(cum[ib] - cum[ia])

    def share_conc(g: float, a: float, b: float):
        sh = g / total if total > 0 else 0.0
        frac_t = (b - a) / duration if duration > 0 else 0.0
        return sh, (sh / frac_t if frac_t > 0 else None)

    segments = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        inside = [ev["kind"] for ev in evs if ev["window_s"][0] <= a and b <= ev["window_s"][1]
                  and ev["window_s"][1] > ev["window_s"][0]]
        g = growth(a, b)
        sh, conc = share_conc(g, a, b)
        ia, ib = np.searchsorted(fine, [a, b])
        segments.append({"t_start_s": float(a), "t_end_s": float(b), "label": "+".join(inside) or "moving",
                         "growth_m": g, "share": sh, "concentration": conc,
                         "error_start_m": float(eb[ia]), "error_end_m": float(eb[ib])})
    for ev in evs:
        a, b = ev["window_s"]
        g = growth(a, b) if b > a else 0.0
        sh, conc = share_conc(g, a, b)
        ev.update(growth_m=g, share=sh, concentration=conc)
    out.update(error_growth_total_m=total, final_drift_m=float(np.linalg.norm(rb[-1] - rb[0])),
               events=evs, segments=segments)

    # where the growth is most concentrated
    def notable(ev):
        return (ev["growth_m"] >= GROWTH_MIN_M and ev["share"] >= SHARE_MIN
                and (ev["concentration"] or 0.0) >= CONCENTRATION_MIN)
    ranked = sorted([ev for ev in evs if ev["window_s"][1] > ev["window_s"][0]], key=lambda ev: -ev["share"])
    if ranked and notable(ranked[0]):
        ev = ranked[0]
        out["grows_most"] = {"kind": ev["kind"], "t_s": ev["t_start_s"], "growth_m": ev["growth_m"],
                             "share": ev["share"], "sentence": _event_sentence(ev, total, t0)}
    elif step.size:
        k = int(np.argmax(step))
        out["grows_most"] = {"kind": "chunk", "t_s": float(fine[k]), "growth_m": float(step[k]),
                             "share": float(step[k] / total) if total > 0 else 0.0,
                             "sentence": (f"no event concentrates the error growth ({total:.2f} m over the run); "
                                          f"the largest is {step[k]:.2f} m between {_fmt_t(fine[k], t0)} and "
                                          f"{fine[k + 1] - t0:.1f} s")}
    # the scale again after the most notable event window: a jump at the onset biases the
    # whole-run Sim3 and hides a scale error that holds everywhere after it (issue 15)
    out["scale_after_event"] = None
    big = sorted([ev for ev in evs if notable(ev)], key=lambda ev: -ev["growth_m"])
    if big and t1 - big[0]["window_s"][1] >= SCALE_SPAN_MIN_S:
        ev = big[0]
        keep = assoc.est.t_s > ev["window_s"][1]
        try:
            sub = M.associate(assoc.est.subset(np.nonzero(keep)[0]), gt)
            a3, s3 = M.ate(sub, "se3"), M.ate(sub, "sim3")
        except VioError:
            sub = None
        if sub is not None:
            e3 = float(np.sqrt(np.mean(a3.trans_err_m ** 2)))
            es = float(np.sqrt(np.mean(s3.trans_err_m ** 2)))
            out["scale_after_event"] = {"kind": ev["kind"], "t_from_s": float(ev["window_s"][1]),
                                        "ate_se3_m": e3, "ate_sim3_m": es, "sim3_scale": float(s3.alignment.s),
                                        "scale_error_pct": (1.0 / s3.alignment.s - 1.0) * 100.0,
                                        "sim3_gain": (1.0 - es / e3) if e3 > 0 else 0.0}

    # error over time (for a plot)
    kb = np.floor((t - t0) / ERROR_BIN_S).astype(int)
    ub = np.unique(kb)
    out["error_over_time"] = {"bin_s": ERROR_BIN_S, "t_s": [float(t[kb == k].mean()) for k in ub],
                              "error_m": [float(e[kb == k].mean()) for k in ub]}

    # --- speed (existing segmentation + fit) and the sign from the pose lag
    seg = M.segment_error_vs_speed(t, e, assoc.speed, segment_s)
    fit = M.fit_error_vs_speed(seg.speed_mps, seg.error_m)
    fit.pop("residuals_m", None)
    fit["segment_s"] = float(segment_s)
    out["error_vs_speed"] = fit
    lag = M.pose_lag(assoc.est, gt, kind="se3")
    out["pose_lag"] = lag
    out["td_correction_s"] = None if lag.get("lag_s") is None else -lag["lag_s"]
    out["pose_lag_gain"] = (1.0 - lag["rmse_at_lag_m"] / lag["rmse_at_zero_m"]
                            if lag.get("lag_s") is not None and lag["rmse_at_zero_m"] > 0 else None)

    # --- a constant offset in the body frame and a time shift, fitted together: r = R_gt l + c - v lag
    out["static_and_lag_fit"] = body_and_lag_fit(r, assoc.gt.R.as_matrix(), _gt_velocity(gt, t))

    # --- rotation: SE3-aligned error and its yaw trend
    E = (se3.est_aligned.R * assoc.gt.R.inv()).as_matrix()     # world-frame rotation error
    yaw = np.degrees(np.unwrap(np.arctan2(E[:, 1, 0], E[:, 0, 0])))
    rot = {"rmse_deg": float(np.sqrt(np.mean(se3.rot_err_deg ** 2))), "yaw_drift_deg": None,
           "yaw_rate_deg_per_min": None, "yaw_r2": None}
    if duration > 0 and np.ptp(t) > 0:
        lr = stats.linregress(t - t0, yaw)
        rot.update(yaw_drift_deg=float(lr.slope * duration), yaw_rate_deg_per_min=float(lr.slope * 60.0),
                   yaw_r2=float(lr.rvalue ** 2) if np.ptp(yaw) > 0 else 0.0)
    out["rotation"] = rot

    # --- interpretation
    centred = assoc.gt.p[:, :2] - assoc.gt.p[:, :2].mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum(centred ** 2, axis=1))))
    out["interpretation"] = _interpret(out, evs, total, t0, radius)
    return out


def _event_sentence(ev: dict, total: float, t0: float) -> str:
    words = KIND_WORDS.get(ev["kind"], ev["kind"].replace("_", " "))
    a, b = ev["window_s"]
    conc = ev["concentration"]
    rate = f" ({conc:.1f}x the run's average rate)" if conc is not None else ""
    if ev["kind"] == "park":
        where = f"during the {b - a:.1f} s park from {_fmt_t(a, t0)}"
    elif ev["t_end_s"] > ev["t_start_s"]:
        where = (f"in the {words} from {_fmt_t(ev['t_start_s'], t0)} to {ev['t_end_s'] - t0:.1f} s "
                 f"and the {EVENT_WINDOW_S:g} s after it")
    else:
        where = f"within {b - a:.1f} s of the {words} at {_fmt_t(ev['t_start_s'], t0)}"
    return (f"{ev['share'] * 100:.0f} % of the error growth ({ev['growth_m']:.2f} m of {total:.2f} m) "
            f"accumulates {where}{rate}")


def _claims(fit: dict, term: str, other: str) -> bool:
    """Whether `term` of body_and_lag_fit explains the error (see EXPLAIN_MIN, UNIQUE_MIN)."""
    if fit.get(f"{term}_explained") is None:
        return False
    return (fit[f"{term}_explained"] >= EXPLAIN_MIN
            and (fit[f"{term}_explained"] >= fit[f"{other}_explained"] or fit[f"{term}_unique"] >= UNIQUE_MIN))


def _interpret(o: dict, evs: list, total: float, t0: float, radius: float) -> list[dict]:
    found = []
    # scale: over the whole run, else after the most notable event (where a jump biases the former)
    def scale_ok(d):
        return (d is not None and d["scale_error_pct"] is not None and abs(d["scale_error_pct"]) > SCALE_ERROR_PCT_MIN
                and d["sim3_gain"] >= SIM3_GAIN_MIN)
    sa = o.get("scale_after_event")
    for d in (o, sa):
        if not scale_ok(d):
            continue
        big = "large" if d["scale_error_pct"] > 0 else "small"
        if d is o:
            where, there, extra = "", "", ""
        else:
            where = f" after the {KIND_WORDS.get(d['kind'], d['kind'])} window (from {_fmt_t(d['t_from_s'], t0)})"
            there = " there"
            extra = (f"; over the whole run only {o['sim3_gain'] * 100:.0f} %, as the jump at the "
                     f"{KIND_WORDS.get(d['kind'], d['kind'])} biases the fit")
        found.append({"points_at": "initialisation", "size_m": d["ate_se3_m"] - d["ate_sim3_m"],
                      "because": (f"the estimate is {abs(d['scale_error_pct']):.1f} % too {big}{where}: Sim3 "
                                  f"alignment (scale {d['sim3_scale']:.4f}) lowers the ATE{there} from "
                                  f"{d['ate_se3_m']:.3f} to {d['ate_sim3_m']:.3f} m ({d['sim3_gain'] * 100:.0f} % of it "
                                  f"is scale{extra}), so look at the initial scale and gravity (or an accelerometer "
                                  f"bias)")})
        break
    # where the error grows
    first_onset = min((ev["t_start_s"] for ev in evs if ev["kind"] == "motion_onset"), default=None)
    inits = [ev for ev in evs if ev["kind"] == "initialisation"]
    for ev in evs:
        if ev["window_s"][1] <= ev["window_s"][0]:
            continue
        if not (ev["growth_m"] >= GROWTH_MIN_M and ev["share"] >= SHARE_MIN
                and (ev["concentration"] or 0.0) >= CONCENTRATION_MIN):
            continue
        s = _event_sentence(ev, total, t0)
        if ev["kind"] == "motion_onset":
            before = [i for i in inits if i["t_start_s"] <= ev["t_start_s"]]
            if ev["t_start_s"] == first_onset:
                pa = "initialisation"
                init = (f", after the initialisation at {_fmt_t(before[-1]['t_start_s'], t0)}" if before else "")
                s += (f"{init}: the state set while still (scale, gravity direction, accelerometer bias) is first "
                      f"tested when the body moves")
            else:
                pa = "park (zero-velocity)"
                s += ": the velocity or biases carried through the park before it are wrong when motion resumes"
        elif ev["kind"] == "park":
            pa = "park (zero-velocity)"
            s += ": the estimate moves while the body is still, so the zero-velocity (static) constraint is not applied"
        else:
            pa = KIND_POINTS_AT.get(ev["kind"], ev["kind"].replace("_", " "))
            s += f": the estimator does not bridge the {KIND_WORDS.get(ev['kind'], ev['kind'])} well"
        found.append({"points_at": pa, "size_m": ev["growth_m"], "because": s, "t_s": ev["t_start_s"]})
    # speed: slope (a time offset) and intercept (a static error)
    f = o["error_vs_speed"]
    lag = o["pose_lag"].get("lag_s")
    if f.get("slope_s") is not None and f.get("slope_stderr_s"):
        z = f["slope_s"] / f["slope_stderr_s"]
        agrees = (lag is not None and abs(lag) >= TIMING_RELEVANCE_S
                  and 1.0 / LAG_AGREE_FACTOR <= f["slope_s"] / abs(lag) <= LAG_AGREE_FACTOR
                  and o["pose_lag_gain"] >= LAG_GAIN_MIN and _claims(o["static_and_lag_fit"], "lag", "lever"))
        if f["slope_s"] >= TIMING_RELEVANCE_S and z >= SLOPE_Z_MIN and f["r2"] >= FIT_R2_MIN and agrees:
            corr = -lag
            late = "later" if corr < 0 else "earlier"
            pl = o["pose_lag"]
            found.append({"points_at": "missing timing effect", "size_m": pl["rmse_at_zero_m"] - pl["rmse_at_lag_m"],
                          "because": (f"the error grows with speed: slope {f['slope_s'] * 1e3:.2f} +- "
                                      f"{f['slope_stderr_s'] * 1e3:.2f} ms (r2 {f['r2']:.2f}, intercept "
                                      f"{f['intercept_m'] * 1e3:.0f} mm), and the poses "
                                      f"{'lag' if lag > 0 else 'lead'} the truth by {abs(lag) * 1e3:.2f} ms "
                                      f"(pose lag {lag * 1e3:+.2f} ms; shifting by it lowers the aligned RMSE from "
                                      f"{pl['rmse_at_zero_m']:.3f} to {pl['rmse_at_lag_m']:.3f} m): the camera stamps "
                                      f"are {abs(corr) * 1e3:.2f} ms "
                                      f"{late} than the td in use assumes (td {corr * 1e3:+.2f} ms); an unmodelled "
                                      f"time effect (exposure, rolling shutter, drift) or a td held wrong")})
    bf = o["static_and_lag_fit"]
    if f.get("intercept_m") is not None and f.get("intercept_stderr_m") and bf.get("lever_unique") is not None:
        zb = f["intercept_m"] / f["intercept_stderr_m"]
        if f["intercept_m"] >= INTERCEPT_MIN_M and zb >= INTERCEPT_Z_MIN and _claims(bf, "lever", "lag"):
            lv = ", ".join(f"{x * 100:+.1f}" for x in bf["lever_m"])
            found.append({"points_at": "extrinsics", "size_m": f["intercept_m"],
                          "because": (f"a static error: the error against speed has an intercept of "
                                      f"{f['intercept_m'] * 1e3:.0f} +- {f['intercept_stderr_m'] * 1e3:.0f} mm (slope "
                                      f"{f['slope_s'] * 1e3:+.2f} ms), and a constant offset in the body frame of "
                                      f"{bf['lever_norm_m'] * 100:.1f} cm ({lv} cm) explains "
                                      f"{bf['lever_explained'] * 100:.0f} % of the residual RMS (a time shift "
                                      f"{bf['lag_explained'] * 100:.0f} %): a lever-arm-like error in the camera-IMU "
                                      f"extrinsics")})
    # rotation
    rot = o["rotation"]
    if rot["yaw_drift_deg"] is not None and abs(rot["yaw_drift_deg"]) >= YAW_DRIFT_MIN_DEG \
            and rot["yaw_r2"] >= TREND_R2_MIN:
        found.append({"points_at": "yaw drift (gyroscope bias)",
                      # the position error of a yaw error growing linearly to d: ~ d/2 at the mean radius
                      "size_m": math.radians(abs(rot["yaw_drift_deg"])) / 2.0 * radius,
                      "because": (f"the yaw error drifts {rot['yaw_drift_deg']:+.2f} deg over the run "
                                  f"({rot['yaw_rate_deg_per_min']:+.2f} deg/min, r2 {rot['yaw_r2']:.2f}; rotation "
                                  f"RMSE {rot['rmse_deg']:.2f} deg): a gyroscope bias not tracked, or a camera-IMU "
                                  f"rotation error")})
    found.sort(key=lambda d: -d["size_m"])
    return found


# ----------------------------------------------------------------------------- a run directory
def _read_run(run_dir: Path):
    from vio.eval.tum import read_tum
    run_dir = Path(run_dir)
    traj, summ = run_dir / "trajectory.tum", run_dir / "summary.json"
    if not traj.is_file():
        raise VioError(f"{run_dir}: no trajectory.tum; is this a `vio run` output directory?")
    if not summ.is_file():
        raise VioError(f"{run_dir}: no summary.json; is this a `vio run` output directory?")
    try:
        summary = json.loads(summ.read_text())
    except json.JSONDecodeError as exc:
        raise VioError(f"{summ}: not valid JSON ({exc})") from None
    return read_tum(traj), summary


def pose_gap_events(t_s: np.ndarray) -> list[tuple]:
    """Holes in a run's poses (trajectory.tum has a pose at every processed camera frame):
    steps longer than POSE_GAP_MIN_S and POSE_GAP_PERIODS median periods."""
    t = np.asarray(t_s, float)
    if t.size < 3:
        return []
    d = np.diff(t)
    lim = max(POSE_GAP_MIN_S, POSE_GAP_PERIODS * float(np.median(d)))
    return [(float(t[i]), float(t[i + 1]), "pose_gap") for i in np.nonzero(d > lim)[0]]


def summary_events(summary: dict, t_first_pose_s: float) -> tuple[list[tuple], list[str]]:
    """Events from what vio.pipeline writes into summary.json, in the IMU clock of
    trajectory.tum, and notes on what it could not place:
      initialisation      the trajectory starts at the initialisation frame (its first pose);
      clock_steps[].t_s   absolute (IMU clock) already;
      reinitialisations[].t_s  seconds from the run's stamp reference (its first IMU sample),
                          which summary.json does not record: placed from the first pose minus
                          init_time_s (the initialiser's first frame), good to the camera's start
                          delay after the first IMU sample;
      counters["imu0:gap_seconds"]  a total only: IMU gaps cannot be placed from summary.json."""
    ev, notes = [], []
    if summary.get("initialisation"):
        ev.append((t_first_pose_s, t_first_pose_s, "initialisation"))
    for st in summary.get("clock_steps") or []:
        if st.get("t_s") is not None:
            ev.append((float(st["t_s"]), float(st["t_s"]), "clock_step"))
    reinits = [x for x in (summary.get("reinitialisations") or []) if x.get("t_s") is not None]
    if reinits:
        t_ref = t_first_pose_s - float(summary.get("init_time_s") or 0.0)
        for x in reinits:
            ev.append((t_ref + float(x["t_s"]), t_ref + float(x["t_s"]), "reinitialisation"))
        notes.append(f"{len(reinits)} re-initialisation(s) placed from the first pose and init_time_s "
                     f"(summary.json has no stamp reference; good to the camera's start delay)")
    gap_s = (summary.get("counters") or {}).get("imu0:gap_seconds")
    if gap_s:
        notes.append(f"the run bridged {float(gap_s):.2f} s of IMU gaps, which summary.json does not place in time; "
                     f"pass them as events (vio.factors.imu.ImuBuffer.gaps plus the first IMU stamp) to test them")
    return ev, notes


def run_error_structure(run_dir, gt_poses: M.Poses, baseline_run_dir=None, *, events=None) -> dict:
    """The residual structure of RUN (after a fix) against gt_poses (metrics.Poses, IMU clock),
    and, with baseline_run_dir (the run before the fix), whether the fix helped less than half.
    `events`: extra (t_start_s, t_end_s, kind) intervals, e.g. IMU gaps from the sequence.
    Returns {"run_dir", "baseline_run_dir", "ate_before_m", "ate_after_m", "ratio",
    "fix_helped_less_than_half", "events_from_run", "notes", "structure", "findings"}:
    structure is error_structure's dict, findings the sentences a report prints (the
    interpretation first, ranked; then the numbers)."""
    est, summary = _read_run(run_dir)
    run_events, notes = summary_events(summary, float(est.t_s[0]))
    run_events += pose_gap_events(est.t_s)
    s = error_structure(est, gt_poses, events=run_events + list(events or []))
    out = {"run_dir": str(run_dir), "baseline_run_dir": None if baseline_run_dir is None else str(baseline_run_dir),
           "ate_before_m": None, "ate_after_m": s["ate_se3_m"], "ratio": None, "fix_helped_less_than_half": None,
           "events_from_run": [{"t_start_s": a, "t_end_s": b, "kind": k} for a, b, k in run_events],
           "notes": notes, "structure": s}
    findings = []
    if baseline_run_dir is not None:
        base, _ = _read_run(baseline_run_dir)
        before = M.ate(M.associate(base, gt_poses), "se3").trans_err_m
        ate_before = float(np.sqrt(np.mean(before ** 2)))
        ratio = s["ate_se3_m"] / ate_before if ate_before > 0 else None
        less = bool(s["ate_se3_m"] > 0.5 * ate_before)
        out.update(ate_before_m=ate_before, ratio=ratio, fix_helped_less_than_half=less)
        findings.append(f"the fix took the ATE (SE3) from {ate_before:.3f} to {s['ate_se3_m']:.3f} m "
                        f"(ratio {ratio:.2f}): " + ("it helped less than half, so the remaining error is "
                                                    "described below" if less else "more than halved"))
    for i, it in enumerate(s["interpretation"], start=1):
        findings.append(f"{i}. points at {it['points_at']}: {it['because']}")
    if not s["interpretation"]:
        findings.append("no structure in the remaining error passes its thresholds (scale, growth at events, "
                        "speed slope or intercept, yaw drift)")
    findings.append(_numbers_sentence(s))
    gm = s.get("grows_most")
    if gm and not any(gm["sentence"] in it["because"] for it in s["interpretation"]):
        findings.append(gm["sentence"])
    findings.extend(notes)
    out["findings"] = findings
    return out


def _numbers_sentence(s: dict) -> str:
    parts = [f"SE3 ATE {s['ate_se3_m']:.3f} m"]
    if s["ate_sim3_m"] is not None:
        parts.append(f"Sim3 ATE {s['ate_sim3_m']:.3f} m (scale error {s['scale_error_pct']:+.1f} %)")
    f = s["error_vs_speed"]
    if f.get("slope_s") is not None:
        neg = " (negative: the error falls with speed, not a time offset)" if f["slope_s"] < 0 else ""
        parts.append(f"error against speed: slope {f['slope_s'] * 1e3:+.2f} ms{neg}, intercept "
                     f"{f['intercept_m'] * 1e3:.0f} mm (r2 {f['r2']:.2f})")
    lag = s["pose_lag"].get("lag_s")
    if lag is not None:
        parts.append(f"pose lag {lag * 1e3:+.2f} ms")
    rot = s["rotation"]
    if rot["yaw_drift_deg"] is not None:
        parts.append(f"yaw drift {rot['yaw_drift_deg']:+.2f} deg (rotation RMSE {rot['rmse_deg']:.2f} deg)")
    parts.append(f"error growth {s['error_growth_total_m']:.2f} m over {s['duration_s']:.1f} s")
    return "; ".join(parts)
