"""Pure math of the offline time-offset calibration: resampling onto one uniform grid over
the overlap, equal-window normalised cross-correlation, sub-sample peak refinement, peak
prominence, and the refusal gate. Plain numpy/scipy arrays in, numbers out.

It must not read files, know about cameras or sequences, or print anything.

Lag sign (defined here, asserted in tests/test_calib.py and by `_check_lag_sign` at import):

    a positive lag k means the camera signal is the gyro signal DELAYED by k samples,
        c[n] = g[n - k],
    i.e. the camera stamps are k samples LATE. Under the project convention
    t_imu = t_cam + td this is td = -k * dt  (see `td_from_lag`).

The hand-checkable toy: g = [0,1,2,1,0], c = [0,0,1,2,1] -> lag +1 -> td = -1 sample period.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal as sps


# ----------------------------------------------------------------------------- resampling
def overlap_grid(t_a: np.ndarray, t_b: np.ndarray, grid_hz: float) -> np.ndarray:
    """Uniform grid (s) at grid_hz covering only the time span both series cover.

    The grid never leaves [max(first stamps), min(last stamps)], so resampling onto it is
    pure interpolation (never extrapolation). Empty when the series do not overlap.
    """
    if grid_hz <= 0:
        raise ValueError("grid_hz must be positive")
    t0 = max(float(t_a[0]), float(t_b[0]))
    t1 = min(float(t_a[-1]), float(t_b[-1]))
    if t1 <= t0:
        return np.zeros(0)
    n = int(np.floor((t1 - t0) * grid_hz + 1e-9)) + 1
    return t0 + np.arange(n) / grid_hz


def resample(t: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of x(t) (t increasing) onto grid; refuses to extrapolate."""
    t = np.asarray(t, float)
    if grid.size and (grid[0] < t[0] - 1e-12 or grid[-1] > t[-1] + 1e-12):
        raise ValueError("grid leaves the sampled span: refusing to extrapolate")
    return np.interp(grid, t, np.asarray(x, float))


def moving_average(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of odd `width` samples (zero phase), edges shrink the window.

    Used to give the gyro the same box filter the camera's frame-to-frame rotation applies
    (a rate between two frames is the mean rate over the frame interval).
    """
    width = int(width)
    if width <= 1:
        return np.asarray(x, float).copy()
    if width % 2 == 0:
        width += 1
    x = np.asarray(x, float)
    k = np.ones(width)
    num = sps.convolve(x, k, mode="same", method="direct" if x.size < 5000 else "auto")
    den = sps.convolve(np.ones_like(x), k, mode="same", method="direct" if x.size < 5000 else "auto")
    return num / den


# ------------------------------------------------------------------ cross-correlation
@dataclass
class XcorrResult:
    lags: np.ndarray        # (2L+1,) integer lags, -L..L (positive: camera late)
    ncc: np.ndarray         # (2L+1,) Pearson correlation at each lag, equal window length
    n_window: int           # samples in EVERY lag's window (= N - 2L)
    k_int: int              # integer lag of the maximum
    lag: float              # sub-sample lag (parabolic refinement through k_int +- 1)
    rho: float              # correlation at the refined peak (parabola vertex value)
    prominence: float       # peak minus the higher of its two bases (topographic prominence)
    margin: float           # peak minus the highest local maximum outside the main lobe
    width: float            # main-lobe width (samples) at half prominence
    at_limit: bool          # integer peak at -L or +L: the true lag may lie outside the range


def ncc_equal_window(g: np.ndarray, c: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Zero-mean normalised cross-correlation of g (gyro) and c (camera) for lags -L..L.

    Guard band: the central part c[L : N-L] is correlated against the shifted windows
    g[L-k : N-L-k], so every lag uses exactly N - 2L samples (no lag is favoured by a
    longer or shorter overlap, no zero padding). Each window is zero-meaned on its own, so
    ncc[k] is the Pearson correlation of the two equal-length windows.

    Returns (lags, ncc, n_window). ncc[k] is high when c[n] ~ g[n - k] (camera late by k).
    """
    g = np.asarray(g, float)
    c = np.asarray(c, float)
    if g.shape != c.shape or g.ndim != 1:
        raise ValueError("g and c must be 1-D arrays of the same length (one grid)")
    L = int(max_lag)
    n = g.size
    m = n - 2 * L
    if L < 1 or m < 2:
        raise ValueError(f"need more than 2*max_lag+1 samples (have {n}, max_lag {L})")
    cw = c[L:n - L]
    c0 = cw - cw.mean()
    # z[j] = sum_l g[l + j] * c0[l], j = 0..2L  (scipy 'valid' correlation). Lag k <-> j = L - k.
    z = sps.correlate(g, c0, mode="valid")
    # window sums of g and g^2 for the centring and the norm of each g window
    cs = np.concatenate([[0.0], np.cumsum(g)])
    cs2 = np.concatenate([[0.0], np.cumsum(g * g)])
    j = np.arange(2 * L + 1)
    s1 = cs[j + m] - cs[j]
    s2 = cs2[j + m] - cs2[j]
    var_g = np.maximum(s2 - s1 * s1 / m, 0.0)        # m * variance of each g window
    den = np.sqrt(var_g) * np.linalg.norm(c0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r_j = np.where(den > 0, z / den, 0.0)        # sum(c0)=0, so centring g is implicit
    lags = np.arange(-L, L + 1)
    ncc = r_j[L - lags]
    return lags, np.clip(ncc, -1.0, 1.0), m


def parabolic_peak(y_m: float, y_0: float, y_p: float) -> tuple[float, float]:
    """Vertex of the parabola through (-1, y_m), (0, y_0), (+1, y_p): (offset, value).

    Offset is in (-1, 1) samples when y_0 is a strict local maximum; 0 when degenerate.
    """
    den = y_m - 2.0 * y_0 + y_p
    if den >= 0:                      # not a maximum (flat or convex): no refinement
        return 0.0, float(y_0)
    d = 0.5 * (y_m - y_p) / den
    d = float(np.clip(d, -0.5, 0.5))  # a true interior maximum keeps |d| <= 0.5
    return d, float(y_0 - 0.25 * (y_m - y_p) * d)


def _main_lobe(y: np.ndarray, i: int) -> tuple[int, int]:
    """Indices [lo, hi] of the main lobe: walk down from the peak until the values rise."""
    lo = i
    while lo > 0 and y[lo - 1] <= y[lo]:
        lo -= 1
    hi = i
    while hi < y.size - 1 and y[hi + 1] <= y[hi]:
        hi += 1
    return lo, hi


def xcorr_peak(g: np.ndarray, c: np.ndarray, max_lag: int) -> XcorrResult:
    """Equal-window NCC, integer peak, parabolic refinement and peak-shape measures."""
    lags, y, m = ncc_equal_window(g, c, max_lag)
    i = int(np.argmax(y))
    at_limit = i == 0 or i == y.size - 1
    if at_limit:
        d, rho = 0.0, float(y[i])
    else:
        d, rho = parabolic_peak(y[i - 1], y[i], y[i + 1])
    # topographic prominence of the highest peak (scipy's definition: bases are the lowest
    # points on each side before a higher peak or the edge; prominence = peak - higher base)
    if at_limit:
        # an edge sample is not a peak to scipy; measure against the lowest value instead
        # (the gate refuses an at-limit peak anyway)
        prom, width = float(y[i] - y.min()), float("nan")
    else:
        prom = float(sps.peak_prominences(y, [i])[0][0])
        width = float(sps.peak_widths(y, [i], rel_height=0.5)[0][0])
    lo, hi = _main_lobe(y, i)
    outside = np.concatenate([y[:lo], y[hi + 1:]])
    if outside.size:
        pk, _ = sps.find_peaks(y)
        others = [y[p] for p in pk if p < lo or p > hi]
        # the edges of the lag range count as maxima too when the values still rise there
        if lo > 0 and y[0] > y[1]:
            others.append(y[0])
        if hi < y.size - 1 and y[-1] > y[-2]:
            others.append(y[-1])
        margin = float(y[i] - max(others)) if others else float(y[i] - outside.max())
    else:
        margin = prom
    return XcorrResult(lags=lags, ncc=y, n_window=m, k_int=int(lags[i]), lag=float(lags[i] + d),
                       rho=rho, prominence=prom, margin=margin, width=width, at_limit=at_limit)


def td_from_lag(lag_samples: float, dt_s: float) -> float:
    """Camera late by `lag_samples` grid samples -> td (s) under t_imu = t_cam + td."""
    return -float(lag_samples) * float(dt_s)


def block_lags(g: np.ndarray, c: np.ndarray, max_lag: int, block_len: int,
               min_std: float) -> tuple[np.ndarray, int]:
    """Refined peak lag of each disjoint block of `block_len` samples (each block with its
    own guard band), keeping only blocks whose g varies by at least `min_std` (std) and whose
    peak is not at the lag limit. Returns (lags of the kept blocks, number of blocks).

    The spread of these lags measures how repeatable the offset is along the sequence; it
    is the basis of the reported uncertainty (std / sqrt(kept)) and of the gate's
    "too uncertain" refusal. (An analytic delay-variance formula from rho was tried and
    over-estimates at high SNR, where the residual is the symmetric interpolation mismatch
    rather than white noise.)
    """
    n = g.size // block_len
    out = []
    for k in range(n):
        sl = slice(k * block_len, (k + 1) * block_len)
        if np.std(g[sl]) < min_std:
            continue
        x = xcorr_peak(g[sl], c[sl], max_lag)
        if not x.at_limit:
            out.append(x.lag)
    return np.asarray(out, float), n


# ---------------------------------------------------------------------------- the gate
@dataclass
class GateThresholds:
    """When the calibration refuses (all documented with units).

    min_rate_std_rad_s: minimum standard deviation (rad/s) of the gyro signal being
        correlated over the overlap; below it the motion does not excite the offset.
    min_rho: minimum Pearson correlation at the peak.
    min_prominence: minimum topographic prominence of the peak (correlation units).
    min_margin: minimum lead of the peak over any other local maximum outside its main
        lobe (correlation units); small margins mean an ambiguous (periodic) answer.
    max_width_s: maximum main-lobe width at half prominence (s); a wider lobe is a flat,
        poorly located peak (slow motion).
    max_sigma_s: maximum uncertainty of td (s), from the spread of the per-block peaks.
    block_s: length of one block for that spread (s); blocks with less rotation than
        min_rate_std_rad_s are left out.
    min_blocks: fewest well-excited blocks for an uncertainty (count).
    """
    min_rate_std_rad_s: float = 0.05
    min_rho: float = 0.6
    min_prominence: float = 0.15
    min_margin: float = 0.1
    max_width_s: float = 0.25
    max_sigma_s: float = 1.0e-3
    block_s: float = 1.5
    min_blocks: int = 3


def gate(x: XcorrResult, rate_std_rad_s: float, dt_s: float,
         th: GateThresholds = GateThresholds(), sigma_s: float | None = None,
         n_blocks: tuple[int, int] | None = None) -> str | None:
    """The refusal gate: None when the value can be trusted, else one clear sentence why not.

    sigma_s: the td uncertainty (s) from `block_lags`, None when it could not be formed;
    n_blocks: (well-excited blocks used, blocks in the overlap).
    """
    if not np.isfinite(rate_std_rad_s) or rate_std_rad_s < th.min_rate_std_rad_s:
        return (f"too little rotation to calibrate td: the gyro rate varies by only "
                f"{rate_std_rad_s:.3f} rad/s (std) over the overlap, need at least "
                f"{th.min_rate_std_rad_s:.3f} rad/s; rotate the sensor rig (shake it) and record again")
    if x.at_limit:
        return (f"the correlation peak is at the lag limit ({x.k_int * dt_s * 1e3:+.1f} ms), so the "
                f"true offset may lie outside the searched range; raise --max-lag-ms")
    if x.rho < th.min_rho:
        return (f"camera and gyro rotation rates correlate poorly (rho = {x.rho:.2f} < {th.min_rho:.2f}); "
                f"check the camera calibration (intrinsics, T_BS) and the tracks")
    if x.prominence < th.min_prominence:
        return (f"the correlation is flat (peak prominence {x.prominence:.3f} < {th.min_prominence:.3f}); "
                f"the motion does not pin down td")
    if x.margin < th.min_margin:
        return (f"the correlation has a second peak almost as high as the first (margin {x.margin:.3f} < "
                f"{th.min_margin:.3f}); the motion is too periodic to tell the offsets apart")
    if np.isfinite(x.width) and x.width * dt_s > th.max_width_s:
        return (f"the correlation peak is too broad ({x.width * dt_s * 1e3:.0f} ms wide at half "
                f"prominence > {th.max_width_s * 1e3:.0f} ms); the motion is too slow to locate td")
    if n_blocks is not None and n_blocks[0] < th.min_blocks:
        return (f"only {n_blocks[0]} of {n_blocks[1]} blocks of {th.block_s:g} s have enough rotation "
                f"(need {th.min_blocks}) to check that td is repeatable; record a longer shake")
    if sigma_s is not None and not sigma_s <= th.max_sigma_s:
        return (f"td is too uncertain: the per-block peaks scatter by sigma = {sigma_s * 1e3:.2f} ms "
                f"> {th.max_sigma_s * 1e3:.2f} ms; rotate the sensor rig faster or longer")
    return None


def _check_lag_sign() -> None:
    """The documented lag sign, on the toy of issue 7 (runs at import; cheap)."""
    lags, y, _ = ncc_equal_window(np.array([0, 1, 2, 1, 0.]), np.array([0, 0, 1, 2, 1.]), 1)
    assert lags[int(np.argmax(y))] == 1, "lag sign convention broken"
    assert td_from_lag(1, 1.0) == -1.0


_check_lag_sign()
