"""IMU preintegration between two arbitrary instants with GTSAM's combined preintegration
(PreintegratedCombinedMeasurements / CombinedImuFactor), so the estimator can re-cut the
intervals whenever the keyframe instants move with td. No I/O, no state."""
from __future__ import annotations

from typing import Protocol

import gtsam
import numpy as np


class ImuCalib(Protocol):
    """What the preintegration needs of an IMU calibration (vio.datasets.types.ImuCalib has
    it): factors sit below the data readers and never import them."""
    gyroscope_noise_density: float
    accelerometer_noise_density: float
    gyroscope_random_walk: float
    accelerometer_random_walk: float


def make_params(imu_calib: ImuCalib, gravity: float = 9.81, noise_scale: float = 1.0,
                integration_sigma: float = 1e-4, gyro_density: float | None = None,
                accel_density: float | None = None) -> gtsam.PreintegrationCombinedParams:
    """Continuous-time noise densities from sensor.yaml (GTSAM divides by dt itself);
    gyro_density / accel_density replace the white-noise densities (gap bridging)."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    s = noise_scale
    gd = s * imu_calib.gyroscope_noise_density if gyro_density is None else gyro_density
    ad = s * imu_calib.accelerometer_noise_density if accel_density is None else accel_density
    p.setGyroscopeCovariance(gd ** 2 * np.eye(3))
    p.setAccelerometerCovariance(ad ** 2 * np.eye(3))
    p.setBiasOmegaCovariance((s * imu_calib.gyroscope_random_walk) ** 2 * np.eye(3))
    p.setBiasAccCovariance((s * imu_calib.accelerometer_random_walk) ** 2 * np.eye(3))
    p.setIntegrationCovariance(integration_sigma ** 2 * np.eye(3))
    return p


class ImuBuffer:
    """IMU samples on a float time axis (seconds from a reference) with interval
    preintegration. Sample k's measurement is held on [t_k, t_k+1) and the interval ends are
    cut exactly at the requested instants (the partial first piece uses the sample before)."""

    def __init__(self, t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                 gap_periods: float = 5.0):
        self.t = np.asarray(t_s, np.float64)
        self.gyro = np.asarray(gyro, np.float64)
        self.accel = np.asarray(accel, np.float64)
        # gaps: sample steps longer than gap_periods x the median period (a USB hiccup, a
        # driver restart). Across one the interpolated signal is made up, not measured.
        d = np.diff(self.t)
        pos = d[d > 0]
        self.period = float(np.median(pos)) if pos.size else 0.0
        big = np.nonzero(d > gap_periods * self.period)[0] if self.period > 0 else np.zeros(0, int)
        self.gaps = np.column_stack([self.t[big], self.t[big + 1]]) if big.size else np.zeros((0, 2))

    def gap_within(self, t0: float, t1: float) -> float:
        """Seconds of [t0, t1] that fall inside IMU gaps."""
        if not len(self.gaps):
            return 0.0
        lo = np.maximum(self.gaps[:, 0], t0)
        hi = np.minimum(self.gaps[:, 1], t1)
        return float(np.sum(np.clip(hi - lo, 0.0, None)))

    def segments(self, t0: float, t1: float):
        """(dt, gyro, accel) pieces covering [t0, t1]; midpoint-interpolated measurements."""
        if t1 <= t0:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        i0 = np.searchsorted(self.t, t0, side="right")
        i1 = np.searchsorted(self.t, t1, side="left")
        cuts = np.concatenate([[t0], self.t[i0:i1], [t1]])
        dt = np.diff(cuts)
        mid = 0.5 * (cuts[:-1] + cuts[1:])
        g = np.column_stack([np.interp(mid, self.t, self.gyro[:, k]) for k in range(3)])
        a = np.column_stack([np.interp(mid, self.t, self.accel[:, k]) for k in range(3)])
        keep = dt > 1e-9
        return dt[keep], g[keep], a[keep]

    def preintegrate(self, params, bias: gtsam.imuBias.ConstantBias, t0: float, t1: float):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        dt, g, a = self.segments(t0, t1)
        for k in range(dt.shape[0]):
            pim.integrateMeasurement(a[k], g[k], float(dt[k]))
        return pim

    def window(self, t0: float, t1: float):
        i0 = np.searchsorted(self.t, t0, side="left")
        i1 = np.searchsorted(self.t, t1, side="right")
        return self.gyro[i0:i1], self.accel[i0:i1]
