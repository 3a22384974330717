"""The measurements behind `vio diagnose`: one discriminating test per effect of
shared/FORMATS.md, on plain arrays (a run's outputs, its inputs, and the probe run's
parameter estimates), each returning a plain dict with the measured numbers, a confidence in
[0, 1] and the evidence as a sentence a user can check against the files.

Confidence calibration (one rule for every effect): an effect is called present when it is
both statistically clear and large enough to matter. For a parameter estimated with a sigma,
confidence = logistic(z; Z0, Z_WIDTH) * logistic(size / relevance; 1, SIZE_WIDTH): z = |value| /
sigma must be well past Z0 = 4 (a clean run's parameters sit within ~2 sigma of their neutral
value) and the effect on td (or on the geometry) must exceed a relevance threshold (RELEVANCE
below). Input-side effects (IMU bursts, frame counter gaps) are counted directly in the data.
The thresholds were chosen on simulated clean and effect runs so that a clean run gives no
confidence above 0.5 (tests/test_diagnose.py checks it).

Sign convention: t_imu = t_cam + td. This module does not read files, plot or run the
estimator (see vio.eval.diagnose).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats

from vio.configs.loader import load_config
from vio.datasets.timefmt import td_words

_DEFAULTS = load_config(None)

Z0 = 4.0            # [sigma] z at which the statistical factor is 0.5
Z_WIDTH = 0.7       # [sigma] logistic width of the statistical factor
SIZE_WIDTH = 0.25   # [-] logistic width of the size factor (in units of the relevance)
RELEVANCE = {
    "time_offset_s": 1.0e-3,       # td error that matters: 1 ms
    "exposure_swing_s": 1.0e-3,    # td swing over the run's exposures: 1 ms
    "drift_change_s": 1.0e-3,      # td change over the run from the drift: 1 ms
    "readout_s": 1.0e-3,           # rolling-shutter readout time of the whole frame: 1 ms
    "rotation_deg": 0.3,           # camera-IMU rotation correction: 0.3 deg
    "lever_m": 0.05,               # lever-arm correction alone: 5 cm (weakly observable)
}
BURST_FRACTION_HALF = 0.05   # fraction of near-equal IMU stamps at which imu_batch is 0.5
# stamps closer than BURST_GAP_RATIO x nominal period are one burst, camera stamp gaps above
# DROP_GAP_RATIO x period are visible drops: the run's models.imu_batch_gap_ratio and
# models.frame_drops_gap_ratio (configs/default.yaml), so the diagnosis sees what the models do
BURST_GAP_RATIO = float(_DEFAULTS["models"]["imu_batch_gap_ratio"])
DROP_GAP_RATIO = float(_DEFAULTS["models"]["frame_drops_gap_ratio"])
EXPOSURE_VARIES_S = 1.0e-4  # exposure spread below which td = td0 + k * exposure is not a separate parameter
STAMP_JUMP_PERIODS = 0.25    # a stamp interval off the counter's by more than this x period is a clock jump


def logistic(x: float, x0: float, width: float) -> float:
    return float(1.0 / (1.0 + math.exp(-(x - x0) / width)))


def parameter_confidence(value: float, sigma: float, size: float, relevance: float) -> tuple[float, float]:
    """(confidence, z) of an estimated parameter: z = |value|/sigma, size its effect (same
    unit as relevance)."""
    if value is None or sigma is None or not np.isfinite(value) or not np.isfinite(sigma):
        return 0.0, float("nan")
    z = abs(value) / max(sigma, 1e-300)
    return logistic(z, Z0, Z_WIDTH) * logistic(abs(size) / relevance, 1.0, SIZE_WIDTH), float(z)


# A test whose smallest detectable size is above this multiple of the relevant size cannot tell
# an effect that matters from none: its verdict is "not testable here", never "absent".
NOT_TESTABLE_RATIO = 2.0


def detectable_value(sigma: float, size_per_value: float, relevance: float) -> float:
    """The smallest |parameter| this data would call present (confidence > 0.5) if the estimate
    landed on it: the 50 %-power size of the test, with this test's own sigma and the confidence
    rule above (both the z factor and the size factor count). Bisection on the monotone rule."""
    if sigma is None or not np.isfinite(sigma) or sigma <= 0 or size_per_value <= 0:
        return float("inf")
    lo, hi = 0.0, max(Z0 * sigma, relevance / size_per_value)
    while parameter_confidence(hi, sigma, hi * size_per_value, relevance)[0] <= 0.5:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if parameter_confidence(mid, sigma, mid * size_per_value, relevance)[0] > 0.5:
            hi = mid
        else:
            lo = mid
    return hi


def verdict(check: dict, sigma: float | None, size_per_value: float, relevance: float, fmt, needs) -> dict:
    """Adds the honest-power verdict to a parameter check: status 'present' (confidence > 0.5),
    'absent' (and the smallest size this data would have detected, which is at most
    NOT_TESTABLE_RATIO x the relevant size) or 'not testable' (that size is larger; ``needs``
    (ratio) says what motion, exposure range or duration would make it testable, ratio being
    detectable / (NOT_TESTABLE_RATIO x relevance)). ``fmt`` formats a size (the unit of relevance)."""
    v_min = detectable_value(sigma, size_per_value, relevance)
    size_min = v_min * size_per_value
    out = dict(check, detectable_value=v_min, detectable_size=size_min)
    if check.get("confidence", 0.0) > 0.5:
        out["status"] = "present"
    elif size_min <= NOT_TESTABLE_RATIO * relevance:
        out["status"] = "absent"
        out["detectable"] = f"this data would have detected {fmt(size_min)} or more"
    else:
        out["status"] = "not testable"
        out["detectable"] = (f"this data could only detect {fmt(size_min)} or more (relevant: {fmt(relevance)})")
        out["needs"] = needs(size_min / (NOT_TESTABLE_RATIO * relevance))
    return out


def _fmt_ms(s: float) -> str:
    return f"{s * 1e3:+.2f} ms"


# ------------------------------------------------------------------ the run's own td
def td_fit_time_exposure(t_s: np.ndarray, td_s: np.ndarray, exposure_s: np.ndarray | None) -> dict:
    """Joint least squares td = a + drift * (t - t0) [+ k * exposure] over the given rows
    (the run's own 'estimating' td rows): drift (s/s) and k separate because the exposure is
    not a linear function of time. Pearson rho of td with exposure and with time."""
    t = np.asarray(t_s, float)
    td = np.asarray(td_s, float)
    out = {"n": int(t.size), "drift_s_per_s": None, "k": None, "rho_time": None, "rho_exposure": None}
    if t.size < 5 or np.ptp(t) <= 0:
        return out
    cols = [np.ones_like(t), t - t[0]]
    has_e = exposure_s is not None and np.ptp(exposure_s) > EXPOSURE_VARIES_S
    if has_e:
        cols.append(np.asarray(exposure_s, float))
    A = np.column_stack(cols)
    c, *_ = np.linalg.lstsq(A, td, rcond=None)
    out["drift_s_per_s"] = float(c[1])
    out["rho_time"] = float(stats.pearsonr(t, td).statistic) if np.ptp(td) > 0 else 0.0
    if has_e:
        out["k"] = float(c[2])
        out["rho_exposure"] = float(stats.pearsonr(exposure_s, td).statistic) if np.ptp(td) > 0 else 0.0
    return out


# ------------------------------------------------------------------ input-side effects
def imu_burst_check(imu_t_ns: np.ndarray, rate_hz: float | None) -> dict:
    """The IMU stamp-difference histogram: burst stamping makes it bimodal, at 0 (samples of a
    burst share a stamp) and at the burst period (size x nominal period)."""
    t = np.asarray(imu_t_ns, np.int64)
    d = np.diff(t).astype(float)
    out = {"effect": "imu_batch", "n_diffs": int(d.size)}
    if d.size < 10:
        return {**out, "confidence": 0.0, "testable": False, "evidence": "fewer than 11 IMU samples"}
    if rate_hz and rate_hz > 0:
        period = 1e9 / float(rate_hz)
    else:   # the MEAN rate: the median stamp difference of a burst-stamped IMU is 0
        period = float(t[-1] - t[0]) / d.size
    near = d < BURST_GAP_RATIO * period
    f0 = float(near.mean())
    far = d[~near]
    gap_periods = float(np.median(far) / period) if far.size else float("nan")
    size_est = float(1.0 / max(1.0 - f0, 1e-9)) if far.size else float("nan")
    conf = 0.0 if f0 <= 0 else float(1.0 / (1.0 + (BURST_FRACTION_HALF / f0) ** 3))
    if f0 > 0:
        ev = (f"{f0 * 100:.1f} % of the {d.size} IMU stamp differences are below {BURST_GAP_RATIO * period * 1e-6:.2f} ms "
              f"({BURST_GAP_RATIO:.0%} of the {period * 1e-6:.2f} ms nominal period); the others are "
              f"{gap_periods * period * 1e-6:.2f} ms ({gap_periods:.1f} periods, median): the samples arrive in "
              f"bursts of about {size_est:.1f} that share one stamp")
    else:
        ev = (f"all {d.size} IMU stamp differences are at least {BURST_GAP_RATIO:.0%} of the "
              f"{period * 1e-6:.2f} ms nominal period (median {np.median(d) * 1e-6:.2f} ms): no burst stamping")
    return {**out, "testable": True, "confidence": conf, "fraction_equal": f0, "period_ns": period,
            "gap_periods_median": gap_periods, "burst_size_estimate": size_est, "evidence": ev}


def td_steps(t_s: np.ndarray, td_s: np.ndarray, status: np.ndarray, period_s: float) -> dict:
    """Jumps of td between consecutive 'estimating' rows larger than half a frame period,
    expressed in frame periods."""
    est = np.asarray(status) == "estimating"
    td = np.asarray(td_s, float)[est]
    t = np.asarray(t_s, float)[est]
    if td.size < 2 or not period_s:
        return {"n": 0, "steps_periods": [], "t_s": []}
    j = np.diff(td)
    big = np.abs(j) > 0.5 * period_s
    return {"n": int(big.sum()), "steps_periods": (j[big] / period_s).tolist(), "t_s": t[1:][big].tolist()}


def frame_drop_check(frame_t_ns: np.ndarray, counter: np.ndarray | None, steps: dict | None = None) -> dict:
    """Camera stamps against the sensor's own frame counter (cam0/sequence.csv): a counter gap
    whose stamp interval is still one period means the driver stamped by its local count of
    delivered frames, so every later stamp is one period early per drop. Without a counter:
    visible stamp gaps (harmless: the stamps stay right) and td steps of a whole frame period
    in the run's td (``steps`` from td_steps)."""
    t = np.asarray(frame_t_ns, np.int64)
    out = {"effect": "frame_drops", "n_frames": int(t.size), "has_counter": counter is not None}
    if t.size < 3:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "fewer than 3 frames"}
    dt = np.diff(t).astype(float)
    period = float(np.median(dt))
    steps_in_stamps = np.rint(dt / period).astype(np.int64)
    stamp_gaps = int(np.sum(dt > DROP_GAP_RATIO * period))
    out.update({"period_ns": period, "stamp_gaps": stamp_gaps,
                "stamp_interval_min_periods": float(dt.min() / period),
                "stamp_interval_max_periods": float(dt.max() / period)})
    if counter is not None:
        c = np.asarray(counter, np.int64)
        dc = np.diff(c)
        lost = int(np.sum(np.clip(dc - 1, 0, None)))
        # a drop the stamps do not show: the counter advanced by more periods than the stamp.
        # The opposite (the stamp jumped further than the counter, or by a fraction of a
        # period) is a step of the camera clock, not a drop: counted as stamp_jumps for clock_step.
        bad = dc > steps_in_stamps
        n_bad = int(bad.sum())
        excess = dt - dc * period
        jump = (~bad) & (np.abs(excess) > STAMP_JUMP_PERIODS * period)
        out["stamp_jumps"] = [{"frame": int(i + 1), "t_s": float((t[i + 1] - t[0]) * 1e-9),
                               "size_s": float(excess[i] * 1e-9)} for i in np.nonzero(jump)[0]]
        shift = int(np.sum((dc - steps_in_stamps)[bad]))
        conf = 0.0 if n_bad == 0 else float(1.0 - 0.3 ** n_bad)
        if n_bad:
            ev = (f"cam0/sequence.csv shows {int(np.sum(dc > 1))} counter gaps ({lost} frames lost), and at {n_bad} "
                  f"frames the camera stamp advanced by fewer periods than the counter: the stamps count "
                  f"delivered frames, so each drop makes every later stamp one period ({period * 1e-6:.1f} ms) "
                  f"early - {shift} periods ({shift * period * 1e-6:.0f} ms) by the last frame")
        elif lost:
            ev = (f"cam0/sequence.csv shows {int(np.sum(dc > 1))} counter gaps ({lost} frames lost) and the camera "
                  f"stamps show the same gaps: the stamps are right, nothing to re-stamp")
        else:
            ev = (f"the frame counter (cam0/sequence.csv) and the {t.size} camera stamps advance together "
                  f"(no gaps, period {period * 1e-6:.1f} ms)")
        out.update({"counter_gaps": int(np.sum(dc > 1)), "frames_lost": lost, "mismatches": n_bad,
                    "stamp_shift_periods": shift, "mismatch_index": (np.nonzero(bad)[0] + 1).tolist()})
        return {**out, "testable": True, "confidence": conf, "evidence": ev}
    n_steps = int((steps or {}).get("n", 0))
    near_whole = [abs(s - round(s)) < 0.25 and abs(round(s)) >= 1 for s in (steps or {}).get("steps_periods", [])]
    n_whole = int(sum(near_whole))
    conf = 0.0 if n_whole == 0 else float(1.0 - 0.4 ** n_whole)
    ev = (f"no frame counter (cam0/sequence.csv); {stamp_gaps} camera stamp gaps above {DROP_GAP_RATIO:g} periods "
          f"(visible drops keep their stamps right) and {n_whole} td steps of a whole frame period "
          f"({period * 1e-6:.1f} ms) among {n_steps} td jumps above half a period")
    return {**out, "testable": True, "confidence": conf, "td_steps": n_steps, "td_steps_whole_period": n_whole,
            "evidence": ev}


# ------------------------------------------------------------------ parameters of the probe
def more_data(span_s: float, what: str = ""):
    """What would make a td-like test testable: its sigma falls as 1 / (image motion x sqrt(duration)),
    so a detectable size r times too large needs r^2 times the duration or r times the motion."""
    return lambda r: (f"about {r * r * span_s:.0f} s of this motion ({r * r:.1f}x this run){what}, or {r:.1f}x "
                      f"faster rotation / image motion")


def _ms(x: float) -> str:
    return f"{x * 1e3:.2f} ms"


def exposure_check(k: float | None, k_sigma: float | None, exposure_s: np.ndarray | None, own: dict | None,
                   span_s: float = 0.0) -> dict:
    out = {"effect": "exposure"}
    if exposure_s is None:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "the sequence has no cam0/exposure.csv"}
    e = np.asarray(exposure_s, float)
    lo, hi = (float(x) for x in np.percentile(e, [5, 95]))
    if hi - lo < EXPOSURE_VARIES_S:
        return {**out, "testable": False, "confidence": 0.0,
                "evidence": f"the exposure barely varies ({lo * 1e3:.2f} to {hi * 1e3:.2f} ms): td = td0 + k * exposure "
                            f"cannot be told from a constant td"}
    if k is None:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "no probe estimate of k"}
    swing = abs(k) * (hi - lo)
    conf, z = parameter_confidence(k, k_sigma, swing, RELEVANCE["exposure_swing_s"])
    ev = (f"with td = td0 + k * exposure, k = {k:+.3f} +- {k_sigma:.3f} ({z:.1f} sigma from 0; +0.5 = stamps at "
          f"exposure start, -0.5 = at its end); over this run's exposures ({lo * 1e3:.1f} to {hi * 1e3:.1f} ms, 5-95 %) "
          f"that moves td by {swing * 1e3:.2f} ms")
    if own and own.get("k") is not None:
        ev += (f"; the run's own td against exposure: slope {own['k']:+.3f}, rho {own['rho_exposure']:+.2f} over "
               f"{own['n']} estimating frames")
    return verdict({**out, "testable": True, "confidence": conf, "z": z, "k": k, "k_sigma": k_sigma,
                    "td_swing_s": swing, "exposure_p5_s": lo, "exposure_p95_s": hi, "evidence": ev},
                   k_sigma, hi - lo, RELEVANCE["exposure_swing_s"], lambda x: f"{_ms(x)} of td swing",
                   more_data(span_s, " with exposures varying as here"))


def drift_check(rate: float | None, rate_sigma: float | None, span_s: float, own: dict | None) -> dict:
    out = {"effect": "clock_drift"}
    if rate is None:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "no probe estimate of the drift rate"}
    change = abs(rate) * span_s
    conf, z = parameter_confidence(rate, rate_sigma, change, RELEVANCE["drift_change_s"])
    ev = (f"the camera clock drifts by {rate * 1e6:+.1f} +- {rate_sigma * 1e6:.1f} ppm ({z:.1f} sigma from 0): "
          f"td changes by {rate * span_s * 1e3:+.2f} ms over the {span_s:.1f} s run")
    if own and own.get("drift_s_per_s") is not None:
        ev += (f"; the run's own td against time: {own['drift_s_per_s'] * 1e6:+.1f} ppm (rho {own['rho_time']:+.2f}) over "
               f"{own['n']} estimating frames")
    return verdict({**out, "testable": True, "confidence": conf, "z": z, "drift_ppm": rate * 1e6,
                    "drift_sigma_ppm": rate_sigma * 1e6, "td_change_s": rate * span_s, "span_s": span_s,
                    "evidence": ev},
                   rate_sigma, span_s, RELEVANCE["drift_change_s"],
                   lambda x: f"{x / max(span_s, 1e-9) * 1e6:.0f} ppm ({_ms(x)} of td change over the run)",
                   more_data(span_s))


def rolling_shutter_check(line_s: float | None, line_sigma: float | None, height_px: int, own: dict | None,
                          span_s: float = 0.0) -> dict:
    out = {"effect": "rolling_shutter"}
    if line_s is None:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "no probe estimate of the line time"}
    readout = abs(line_s) * height_px
    conf, z = parameter_confidence(line_s, line_sigma, readout, RELEVANCE["readout_s"])
    ev = (f"per-row capture times fit a line time of {line_s * 1e6:+.2f} +- {line_sigma * 1e6:.2f} us ({z:.1f} sigma "
          f"from 0): the {height_px} rows are read out over {readout * 1e3:.2f} ms")
    if own and own.get("line_time_s") is not None:
        ev += (f"; this run's residuals along the image velocity against (row - H/2) x speed: slope "
               f"{own['line_time_s'] * 1e6:+.2f} us over {own['n']} observations (the poses absorb most of it)")
    return verdict({**out, "testable": True, "confidence": conf, "z": z, "line_time_s": line_s,
                    "line_time_sigma_s": line_sigma, "readout_s": readout, "evidence": ev},
                   line_sigma, float(height_px), RELEVANCE["readout_s"],
                   lambda x: f"a line time of {x / height_px * 1e6:.1f} us ({_ms(x)} readout)", more_data(span_s))


def residual_row_fit(residual_xy, vel_xy, row_minus_half_px, focal_px: float, min_speed: float = 0.05) -> dict:
    """Residual component along the image velocity (normalised) regressed on
    (row - H/2) * |v|: an unmodelled line time l shows as slope -l (a row captured later sees
    the feature further along its motion). Returns line_time_s = -slope and the binned curve."""
    r = np.asarray(residual_xy, float)
    v = np.asarray(vel_xy, float)
    row = np.asarray(row_minus_half_px, float)
    sp = np.linalg.norm(v, axis=1)
    m = sp > min_speed
    if m.sum() < 50:
        return {"n": int(m.sum()), "line_time_s": None}
    u = np.sum(r[m] * v[m], axis=1) / sp[m]
    x = row[m] * sp[m]
    A = np.column_stack([np.ones(m.sum()), x])
    c, *_ = np.linalg.lstsq(A, u, rcond=None)
    res = u - A @ c
    cov = np.var(res) * np.linalg.inv(A.T @ A)
    edges = np.quantile(x, np.linspace(0, 1, 13))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 11)
    xb = np.array([x[idx == b].mean() for b in range(12)])
    ub = np.array([u[idx == b].mean() for b in range(12)])
    eb = np.array([u[idx == b].std() / math.sqrt(max(1, (idx == b).sum())) for b in range(12)])
    return {"n": int(m.sum()), "line_time_s": float(-c[1]), "line_time_sigma_s": float(math.sqrt(cov[1, 1])),
            "bins_x": xb.tolist(), "bins_res_px": (ub * focal_px).tolist(), "bins_err_px": (eb * focal_px).tolist(),
            "intercept_px": float(c[0] * focal_px)}


def residual_grid(xy, residual_xy, focal_px: float, cu_cv_px, size_px, n: int = 4) -> dict:
    """Mean residual vector per cell of an n x n grid over the image, and the chi-square of
    those means against the residual scatter (about 2 n^2 for unstructured residuals): a
    static camera-IMU error leaves a residual pattern over the image."""
    xy = np.asarray(xy, float)
    r = np.asarray(residual_xy, float) * focal_px
    u = xy[:, 0] * focal_px + cu_cv_px[0]
    v = xy[:, 1] * focal_px + cu_cv_px[1]
    gx = np.clip((u / size_px[0] * n).astype(int), 0, n - 1)
    gy = np.clip((v / size_px[1] * n).astype(int), 0, n - 1)
    sig = float(np.sqrt(np.mean(r ** 2) / 2.0)) if r.size else 1.0
    mean = np.zeros((n, n, 2))
    count = np.zeros((n, n), int)
    chi2 = 0.0
    dof = 0
    for i in range(n):
        for j in range(n):
            m = (gx == i) & (gy == j)
            count[j, i] = int(m.sum())
            if count[j, i] >= 10:
                mean[j, i] = r[m].mean(0)
                chi2 += count[j, i] * float(np.sum(mean[j, i] ** 2)) / sig ** 2
                dof += 2
    return {"n": n, "mean_px": mean.tolist(), "count": count.tolist(), "chi2": chi2, "dof": dof,
            "sigma_px": sig}


def extrinsics_check(T_written: np.ndarray | None, T_estimated: np.ndarray | None, evs: dict | None,
                     grid: dict | None, sigma_rot_trans=None, span_s: float = 0.0) -> dict:
    """The probe's estimated camera-IMU extrinsic against sensor.yaml: rotation correction
    (well observable) and lever-arm correction (weakly observable on planar motion, hence the
    high relevance threshold), each scored like a parameter with the probe's marginal sigma
    (the RMS of its three axes), with the run's error-vs-speed intercept and residual pattern
    as supporting numbers (not scored: an unmodelled td or exposure raises them too). The
    verdict's power is that of the rotation; without a sigma only the size is scored."""
    from scipy.spatial.transform import Rotation
    out = {"effect": "extrinsics"}
    if T_written is None or T_estimated is None:
        return {**out, "testable": False, "confidence": 0.0, "evidence": "no probe estimate of the extrinsics"}
    Tw = np.asarray(T_written, float)
    Te = np.asarray(T_estimated, float)
    rot_deg = float(np.degrees(Rotation.from_matrix(Te[:3, :3] @ Tw[:3, :3].T).magnitude()))
    dlever = Te[:3, 3] - Tw[:3, 3]
    lever_m = float(np.linalg.norm(dlever))
    if sigma_rot_trans is not None:
        sg = np.asarray(sigma_rot_trans, float)
        s_rot = float(np.degrees(np.sqrt(np.mean(sg[:3] ** 2))))
        s_lev = float(np.sqrt(np.mean(sg[3:] ** 2)))
        c_rot, z_rot = parameter_confidence(rot_deg, s_rot, rot_deg, RELEVANCE["rotation_deg"])
        c_lev, z_lev = parameter_confidence(lever_m, s_lev, lever_m, RELEVANCE["lever_m"])
        zs = f" ({z_rot:.1f} and {z_lev:.1f} sigma: +-{s_rot:.2f} deg, +-{s_lev * 100:.1f} cm)"
    else:
        s_rot = s_lev = None
        z_rot = z_lev = float("nan")
        c_rot = logistic(rot_deg / RELEVANCE["rotation_deg"], 1.0, SIZE_WIDTH)
        c_lev = logistic(lever_m / RELEVANCE["lever_m"], 1.0, SIZE_WIDTH)
        zs = " (no sigma from the probe: size alone scored)"
    conf = max(c_rot, c_lev)
    ev = (f"estimating the camera-IMU extrinsic moves the rotation by {rot_deg:.2f} deg and the lever arm by "
          f"{lever_m * 100:.1f} cm ({', '.join(f'{x * 100:+.1f}' for x in dlever)} cm) from cam0/sensor.yaml{zs} "
          f"(relevant above {RELEVANCE['rotation_deg']:g} deg or {RELEVANCE['lever_m'] * 100:g} cm)")
    if evs and evs.get("intercept_m") is not None:
        ev += (f"; this run's error against speed has an intercept of {evs['intercept_m'] * 1e3:.1f} mm "
               f"(a static error; slope {evs['slope_s'] * 1e3:+.2f} ms, r2 {evs['r2']:.2f})")
    if grid and grid.get("dof"):
        ev += (f"; the mean residual over a {grid['n']}x{grid['n']} image grid has chi2 {grid['chi2']:.0f} for "
               f"{grid['dof']} degrees of freedom")
    z = max(z_rot, z_lev) if s_rot is not None else float("nan")
    res = {**out, "testable": True, "confidence": float(conf), "z": z, "rotation_deg": rot_deg, "lever_m": lever_m,
           "rotation_sigma_deg": s_rot, "lever_sigma_m": s_lev, "lever_correction_m": dlever.tolist(), "evidence": ev}
    if s_rot is None:
        return res
    return verdict(res, s_rot, 1.0, RELEVANCE["rotation_deg"], lambda x: f"a rotation error of {x:.2f} deg",
                   more_data(span_s))


def time_offset_check(td_fixed_s: float, td_probe_s: float | None, td_probe_sigma_s: float | None,
                      evs: dict | None, span_s: float = 0.0) -> dict:
    """A run with td fixed: the probe (td online) against the fixed value; the run's
    error-vs-speed slope as supporting evidence (a pose lag grows with speed)."""
    out = {"effect": "time_offset", "td_fixed_s": td_fixed_s}
    if td_probe_s is None:
        if evs and evs.get("slope_s") is not None and evs.get("slope_stderr_s"):
            z = abs(evs["slope_s"]) / evs["slope_stderr_s"]
            conf = logistic(z, Z0, Z_WIDTH) * logistic(abs(evs["slope_s"]) / RELEVANCE["time_offset_s"], 1.0, SIZE_WIDTH)
            ev = (f"td was fixed at {_fmt_ms(td_fixed_s)} and the run's error grows with speed: slope "
                  f"{evs['slope_s'] * 1e3:+.2f} +- {evs['slope_stderr_s'] * 1e3:.2f} ms (r2 {evs['r2']:.2f})")
            return {**out, "testable": True, "confidence": conf, "z": z, "evidence": ev}
        return {**out, "testable": False, "confidence": 0.0, "evidence": "no probe td and no error-vs-speed fit"}
    d = td_probe_s - td_fixed_s
    conf, z = parameter_confidence(d, td_probe_sigma_s, d, RELEVANCE["time_offset_s"])
    ev = (f"td was fixed at {_fmt_ms(td_fixed_s)}, but with td online the data give {td_words(td_probe_s, td_probe_sigma_s)}, "
          f"{abs(d) * 1e3:.2f} ms away ({z:.1f} sigma)")
    if evs and evs.get("slope_s") is not None:
        ev += (f"; this run's error against speed: slope {evs['slope_s'] * 1e3:+.2f} ms, intercept "
               f"{evs['intercept_m'] * 1e3:.1f} mm (r2 {evs['r2']:.2f})")
    return verdict({**out, "testable": True, "confidence": conf, "z": z, "td_online_s": td_probe_s,
                    "td_online_sigma_s": td_probe_sigma_s, "td_difference_s": d, "evidence": ev},
                   td_probe_sigma_s, 1.0, RELEVANCE["time_offset_s"], lambda x: f"a td error of {_ms(x)}",
                   more_data(span_s))


def clock_step_check(run_steps, probe_steps, td_mode: str, stamp_jumps=None, t0_s: float = 0.0) -> dict:
    """clock_step: the camera-IMU offset jumped (a PTP/NTP correction, a driver restart).
    Detected by a td-online run (the run itself, or the probe when the run held td fixed):
    each step's size over its sigma gives the confidence. Jumps of the camera stamps against
    the frame counter (frame_drop_check's stamp_jumps) are supporting evidence, and the finding
    itself when no td-online run is there to look. Step times (IMU clock, s) are said from t0_s
    (the first frame), like the stamp jumps."""
    steps = run_steps if td_mode == "online" else probe_steps
    jumps = list(stamp_jumps or [])
    jtxt = ("; the camera stamps jump against the frame counter: " + "; ".join(
        f"{1e3 * j['size_s']:+.1f} ms at t = {j['t_s']:.2f} s (frame {j['frame']})" for j in jumps[:5])) if jumps else ""
    if steps is None and jumps:
        return {"effect": "clock_step", "testable": True, "confidence": float(1.0 - 0.3 ** len(jumps)),
                "stamp_jumps": jumps, "evidence": "no td-online run to look for steps in" + jtxt}
    if steps is None:
        return {"effect": "clock_step", "testable": False, "confidence": 0.0,
                "evidence": "no td-online run to look for steps in"}
    if not steps:
        return {"effect": "clock_step", "testable": True, "confidence": 0.0,
                "evidence": "no clock step detected by the td-online "
                            + ("run" if td_mode == "online" else "probe") + jtxt}
    z = [abs(st["size_s"]) / max(st.get("sigma_s") or 1e-4, 1e-5) for st in steps]
    conf = float(min(1.0, max(z) / 10.0))
    # t_imu = t_cam + td: td falling means the camera stamps became later
    parts = [f"{1e3 * st['size_s']:+.1f} ms at t = {st['t_s'] - t0_s:.2f} s (camera stamps "
             f"{abs(1e3 * st['size_s']):.1f} ms {'later' if st['size_s'] < 0 else 'earlier'})"
             for st in steps]
    return {"effect": "clock_step", "testable": True, "confidence": conf, "steps": steps, "z": float(max(z)),
            "evidence": f"td jumped {len(steps)} time(s): " + "; ".join(parts)
                        + " (a clock correction or a driver restart, not drift; td online follows it)" + jtxt}
