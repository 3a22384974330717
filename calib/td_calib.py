"""Offline camera-IMU time offset td by cross-correlating rotation rates (issue 7).

The gyro rate (imu0, rotated into the body frame) is correlated against the camera-derived
rotation rate between consecutive frames (vio.calib.camrot). Both are resampled onto ONE
uniform grid over their overlap only (never extrapolated), the gyro first box-filtered over
one frame interval (the camera's frame-to-frame rotation is the mean rate over the
interval; the box is symmetric, so it adds no delay). The lag of the normalised
cross-correlation peak (equal window at every lag, parabolic sub-sample refinement) gives
the offset, and a gate refuses when the motion does not pin it down (vio.calib.xcorr.gate).

Sign: t_imu = t_cam + td. Camera stamps late by d  =>  c(t) = g(t - d)  =>  lag +d  =>  td = -d.

Signal (``signal=``):
  "norm"       |omega|: independent of the camera-IMU rotation, so an extrinsic error in
               T_BS cannot hurt it; the default choice when it is sharp enough.
  "best_axis"  the body axis with the largest angular-acceleration variance (the one whose
               correlation peak is sharpest), signed; needs a correct T_BS rotation.
  "auto"       (default) both; of those the gate accepts, the one with the smaller per-block
               sigma wins (if neither passes, the refusal of the more prominent is reported).

It must not change the sequence, run the estimator, or print (the CLI prints).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vio.errors import VioError

from . import xcorr
from .camrot import CamRates, RotFitConfig, camera_rates

SIGNALS = ("auto", "norm", "best_axis")


@dataclass
class CalibResult:
    td_s: float | None            # None when refused; t_imu = t_cam + td
    rho: float                    # correlation at the (refined) peak
    prominence: float             # topographic prominence of the peak (correlation units)
    refused: bool
    reason: str                   # one sentence; "" when accepted
    td_sigma_s: float | None = None   # 1-sigma of td from the per-block spread (None: too few blocks)
    n_blocks: int = 0             # well-excited blocks behind td_sigma_s
    signal: str = ""              # "norm" | "best_axis" (the one used)
    axis: int | None = None       # body axis for best_axis
    margin: float = float("nan")  # lead over the highest other local maximum
    width_ms: float = float("nan")  # main-lobe width at half prominence
    td_integer_s: float | None = None  # integer-lag peak alone (before refinement)
    td_candidate_s: float | None = None  # the peak's td even when refused (diagnostics only)
    lag_samples: float = float("nan")
    grid_hz: float = float("nan")
    max_lag_ms: float = float("nan")
    n_window: int = 0             # grid samples in every lag's window
    rate_std_rad_s: float = float("nan")   # excitation: std of the correlated gyro signal
    overlap_s: float = 0.0
    n_camera_rates: int = 0       # frame pairs that gave a rotation
    n_frame_pairs: int = 0        # frame pairs tried
    lags_s: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    ncc: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    alternatives: dict = field(default_factory=dict, repr=False)   # other signal's summary

    def to_dict(self) -> dict:
        """Plain JSON-serialisable summary (no arrays)."""
        def f(x):
            return None if x is None or (isinstance(x, float) and not np.isfinite(x)) else x
        return {"td_s": f(self.td_s), "rho": f(self.rho), "prominence": f(self.prominence),
                "refused": bool(self.refused), "reason": self.reason,
                "td_sigma_s": f(self.td_sigma_s), "n_blocks": int(self.n_blocks), "signal": self.signal,
                "axis": self.axis, "margin": f(self.margin), "width_ms": f(self.width_ms),
                "td_integer_s": f(self.td_integer_s), "td_candidate_s": f(self.td_candidate_s),
                "lag_samples": f(self.lag_samples), "grid_hz": f(self.grid_hz),
                "max_lag_ms": f(self.max_lag_ms), "n_window": int(self.n_window),
                "rate_std_rad_s": f(self.rate_std_rad_s), "overlap_s": f(self.overlap_s),
                "n_camera_rates": int(self.n_camera_rates), "n_frame_pairs": int(self.n_frame_pairs),
                "alternatives": self.alternatives}


def _refusal(reason: str, **kw) -> CalibResult:
    return CalibResult(td_s=None, rho=float("nan"), prominence=float("nan"), refused=True,
                       reason=reason, **kw)


def _one_signal(kind: str, gyro_g: np.ndarray, cam_g: np.ndarray, L: int, dt: float, th: xcorr.GateThresholds, common: dict) -> CalibResult:
    if kind == "norm":
        g = np.linalg.norm(gyro_g, axis=1)
        c = np.linalg.norm(cam_g, axis=1)
        axis = None
    else:
        # best excited = largest variance of the angular ACCELERATION: the information a
        # signal carries about a delay grows with its squared derivative (the curvature of
        # its autocorrelation at zero), not with its variance (a slow large swing is broad)
        axis = int(np.argmax(np.var(np.diff(gyro_g, axis=0), axis=0)))
        g, c = gyro_g[:, axis], cam_g[:, axis]
    rate_std = float(np.std(g))
    x = xcorr.xcorr_peak(g, c, L)
    block_len = max(int(round(th.block_s / dt)), 4 * L + 4)
    blk, n_blk = xcorr.block_lags(g, c, L, block_len, th.min_rate_std_rad_s)
    sigma = (float(np.std(blk, ddof=1)) * dt / np.sqrt(blk.size)) if blk.size >= max(2, th.min_blocks) else None
    reason = xcorr.gate(x, rate_std, dt, th, sigma_s=sigma, n_blocks=(int(blk.size), int(n_blk)))
    td = xcorr.td_from_lag(x.lag, dt)
    return CalibResult(td_s=None if reason else td, rho=x.rho, prominence=x.prominence,
                       refused=reason is not None, reason=reason or "", signal=kind, axis=axis,
                       td_sigma_s=sigma, n_blocks=int(blk.size),
                       margin=x.margin, width_ms=x.width * dt * 1e3,
                       td_integer_s=xcorr.td_from_lag(x.k_int, dt), td_candidate_s=td,
                       lag_samples=x.lag, n_window=x.n_window, rate_std_rad_s=rate_std,
                       lags_s=x.lags * dt, ncc=x.ncc, **common)


def calibrate_td_from_rates(t_imu_s: np.ndarray, gyro_B: np.ndarray, cam: CamRates,
                            max_lag_ms: float = 100.0, grid_hz: float | None = None,
                            signal: str = "auto",
                            thresholds: xcorr.GateThresholds = xcorr.GateThresholds()) -> CalibResult:
    """td from body-frame gyro samples (IMU clock) and camera rates (camera clock).

    max_lag_ms: the searched offsets are -max_lag_ms..+max_lag_ms (ms).
    grid_hz: the common resampling grid (Hz); default the IMU rate.
    """
    if signal not in SIGNALS:
        raise VioError(f"unknown signal {signal!r}; choose one of {', '.join(SIGNALS)}")
    if not (np.isfinite(max_lag_ms) and max_lag_ms > 0):
        raise VioError(f"--max-lag-ms must be a positive number of milliseconds, got {max_lag_ms}")
    t_imu_s = np.asarray(t_imu_s, float)
    # the MEAN rate: a median of the stamp differences is 0 for burst-stamped IMUs (imu_batch)
    span = float(t_imu_s[-1] - t_imu_s[0]) if t_imu_s.size > 1 else 0.0
    imu_hz = (t_imu_s.size - 1) / span if span > 0 else float("nan")
    grid_hz = float(grid_hz) if grid_hz else imu_hz
    if not (np.isfinite(grid_hz) and grid_hz > 0):
        raise VioError("cannot choose a resampling grid: the IMU has fewer than two samples")
    common = dict(grid_hz=grid_hz, max_lag_ms=float(max_lag_ms), n_camera_rates=len(cam),
                  n_frame_pairs=cam.n_pairs_tried)
    if len(cam) < 20:
        return _refusal(f"only {len(cam)} of {cam.n_pairs_tried} consecutive frame pairs gave a camera "
                        f"rotation (need at least 20); check the tracks and the camera calibration",
                        **common)
    # the gyro gets the camera's box filter: one median frame interval, centred (zero phase)
    dt_cam = float(np.median(cam.dt_s))
    width = int(round(dt_cam * imu_hz))
    gyro_f = np.column_stack([xcorr.moving_average(gyro_B[:, i], width) for i in range(3)])
    grid = xcorr.overlap_grid(t_imu_s, cam.t_mid_s, grid_hz)
    dt = 1.0 / grid_hz
    L = int(round(max_lag_ms * 1e-3 * grid_hz))
    overlap_s = float(grid[-1] - grid[0]) if grid.size else 0.0
    common["overlap_s"] = overlap_s
    need_s = max(2 * max_lag_ms * 1e-3 + 2.0, thresholds.min_blocks * thresholds.block_s)
    if L < 2:
        raise VioError(f"--max-lag-ms {max_lag_ms:g} is less than two grid samples at {grid_hz:g} Hz")
    if grid.size < 2 * L + 3 or overlap_s < need_s:
        return _refusal(f"the gyro and camera overlap only {overlap_s:.2f} s; need at least "
                        f"{need_s:.1f} s for a +-{max_lag_ms:g} ms search", **common)
    gyro_g = np.column_stack([xcorr.resample(t_imu_s, gyro_f[:, i], grid) for i in range(3)])
    cam_g = np.column_stack([xcorr.resample(cam.t_mid_s, cam.omega_B[:, i], grid) for i in range(3)])
    kinds = ("norm", "best_axis") if signal == "auto" else (signal,)
    results = [_one_signal(k, gyro_g, cam_g, L, dt, thresholds, common) for k in kinds]
    ok = [r for r in results if not r.refused]
    pool = ok if ok else results
    if ok:   # the most repeatable accepted value (smallest per-block sigma)
        best = min(ok, key=lambda r: r.td_sigma_s if r.td_sigma_s is not None else np.inf)
    else:    # report the refusal of the sharper of the two
        best = max(pool, key=lambda r: (r.prominence if np.isfinite(r.prominence) else -1.0))
    for r in results:
        if r is not best:
            best.alternatives[r.signal] = {k: v for k, v in r.to_dict().items() if k != "alternatives"}
    return best


def gyro_body(seq) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, gyro in the body frame (N,3)) of a Sequence (IMU clock)."""
    R_BI = np.asarray(seq.imu_calib.T_BS, float)[:3, :3]
    return np.asarray(seq.imu.t_ns, np.int64) * 1e-9, np.asarray(seq.imu.gyro, float) @ R_BI.T


def calibrate_td(seq, max_lag_ms: float = 100.0, grid_hz: float | None = None, signal: str = "auto",
                 thresholds: xcorr.GateThresholds = xcorr.GateThresholds(),
                 rot_cfg: RotFitConfig = RotFitConfig(), progress: bool = False) -> CalibResult:
    """td of a vio.datasets.types.Sequence (see the module docstring); never raises for
    poor motion, it refuses (CalibResult.refused with a sentence in .reason)."""
    if seq.imu is None or len(seq.imu) < 2:
        raise VioError("the sequence has no IMU samples, so td cannot be calibrated")
    t_imu, w_B = gyro_body(seq)
    cam = camera_rates(seq, rot_cfg, progress=progress)
    return calibrate_td_from_rates(t_imu, w_B, cam, max_lag_ms=max_lag_ms, grid_hz=grid_hz,
                                   signal=signal, thresholds=thresholds)


def initial_td_from_calib(seq, **kw) -> tuple[float | None, CalibResult]:
    """For `vio run --td-init calib`: (td_s, result), td_s None when the gate refused."""
    res = calibrate_td(seq, **kw)
    return (None if res.refused else res.td_s), res
