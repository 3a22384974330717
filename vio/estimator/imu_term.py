"""The IMU term: GTSAM CombinedImuFactors between consecutive keyframes, cut at the
keyframes' instants t_cam + s(theta), the honest noise across an IMU gap, the body rates at
an instant, and the shift of a state along its own motion (a re-cut).

Owns: the preintegration parameters and the IMU buffer it reads. Must not touch: values,
factors, the prior (the caller passes states in and gets factors and states back)."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.factors.imu import ImuBuffer, make_params


# instants whose raw IMU means body_rates keeps (a window has ~11, a run re-cuts them)
RATE_CACHE = 512


class ImuTerm:
    def __init__(self, cfg_imu: dict, imu: ImuBuffer, imu_calib):
        self.ic = cfg_imu
        self.imu = imu
        self.imu_calib = imu_calib
        self.params = make_params(imu_calib, cfg_imu["gravity"], cfg_imu["noise_scale"],
                                  cfg_imu["integration_sigma"])
        self.gravity = np.array([0.0, 0.0, -cfg_imu["gravity"]])
        self.rate_window_s = float(cfg_imu["rate_window_ms"]) * 1e-3
        self._means: dict = {}           # instant -> raw (gyro, accel) means (body_rates)

    def gap_params(self, gap_s: float):
        """Preintegration noise for an interval that overlaps an IMU gap of gap_s seconds:
        the motion there was not measured, only bounded. An unknown acceleration of std A
        (imu.gap_accel_sigma) moves the velocity by ~A gap_s, which a white-noise density
        of A sqrt(gap_s) reproduces over the gap; likewise the rotation rate. The factor then
        still links the states, but the window relies on vision there."""
        ic = self.ic
        nd_a = self.imu_calib.accelerometer_noise_density * ic["noise_scale"]
        nd_g = self.imu_calib.gyroscope_noise_density * ic["noise_scale"]
        ad = max(nd_a, float(ic["gap_accel_sigma"]) * np.sqrt(gap_s))
        gd = max(nd_g, float(ic["gap_gyro_sigma"]) * np.sqrt(gap_s))
        return make_params(self.imu_calib, ic["gravity"], ic["noise_scale"],
                           ic["integration_sigma"], gyro_density=gd, accel_density=ad)

    def factor(self, values: gtsam.Values, a, b):
        """(CombinedImuFactor from keyframe a to b, its preintegration) at a's bias in values."""
        bias = values.atConstantBias(B(a.id))
        gap = self.imu.gap_within(a.t_state, b.t_state)
        params = self.params if gap <= 0 else self.gap_params(gap)
        pim = self.imu.preintegrate(params, bias, a.t_state, b.t_state)
        return gtsam.CombinedImuFactor(X(a.id), V(a.id), X(b.id), V(b.id), B(a.id), B(b.id), pim), pim

    def body_rates(self, t: float, bias):
        """(angular rate, specific force) of the body at instant t, bias removed: the mean
        of the IMU samples within +-imu.rate_window_ms. Both uses (the image velocity that
        multiplies td, the state shift of a re-cut) need the SMOOTH motion: a rotor vibration
        (100+ Hz, 0.05 rad/s) in a +-6 ms mean put 20 px/s of made-up image velocity on a
        parked, vibrating platform and pulled td by 6 ms; +-25 ms averages it out and
        attenuates a 3 Hz motion by 4 %. None when there is no sample."""
        means = self._raw_means(t)
        if means is None:
            return None
        return means[0] - bias.gyroscope(), means[1] - bias.accelerometer()

    def gyro_mean(self, t: float):
        """The raw gyro mean of body_rates at instant t (bias not removed; None: no sample)."""
        means = self._raw_means(t)
        return None if means is None else means[0]

    def _raw_means(self, t: float):
        means = self._means.get(t)
        if means is None and t not in self._means:
            # the raw means at an instant are asked for by every solve of a frame's window
            # (the predicted image velocities): kept for the last few hundred instants
            h = self.rate_window_s
            gy, ac = self.imu.window(t - h, t + h)
            means = (gy.mean(0), ac.mean(0)) if gy.shape[0] else None
            if len(self._means) >= RATE_CACHE:
                self._means.clear()
            self._means[t] = means
        return means

    def motion_excitation(self, t0: float, t1: float, bias) -> tuple[float, float]:
        """(spread, rate) of the IMU's smooth signal over [t0, t1]: how far the motion departs
        from constant velocity, which is the one motion where a time shift is exactly a
        shift along the track (td unobservable at every order, however the features move).
        The samples are averaged over bins of 2 x imu.rate_window_ms (rotor vibration out);
        spread = the larger RMS deviation of the gyro or the accelerometer bin means from
        their own mean, in units of a bin mean's white noise (the sensor's noise densities,
        not noise_scale's inflated ones): ~1.0 for constant velocity and orientation, > 10
        for any manoeuvre measured here. rate = |mean gyro - bias| [rad/s]: a steady turn
        has no spread and still moves the image by omega x td. (inf, inf) when the span has
        fewer than 4 bins with samples (too short to tell: the window-information gate
        decides alone)."""
        b = 2.0 * self.rate_window_s
        sp = self.imu.span(t0, t1)
        k = np.floor((self.imu.t[sp] - t0) / b).astype(np.int64)
        if not k.size:
            return np.inf, np.inf
        cnt = np.bincount(k)
        have = cnt > 0
        if have.sum() < 4:
            return np.inf, np.inf
        spread = 0.0
        rate = np.inf
        for sig, dens, is_gyro in ((self.imu.gyro[sp], self.imu_calib.gyroscope_noise_density, True),
                                   (self.imu.accel[sp], self.imu_calib.accelerometer_noise_density, False)):
            m = np.stack([np.bincount(k, sig[:, j], cnt.size) for j in range(3)], 1)[have] / cnt[have, None]
            noise = dens / np.sqrt(b) if dens > 0 else np.inf
            rms = np.sqrt(((m - m.mean(0)) ** 2).sum(1).mean() / 3.0)
            spread = max(spread, rms / noise)
            if is_gyro:
                rate = float(np.linalg.norm(m.mean(0) - bias.gyroscope()))
        return float(spread), rate

    def motion_at(self, pose: gtsam.Pose3, rates):
        """(body rate, world acceleration) for a shift along the motion; without IMU samples
        the body is taken as not rotating and not accelerating."""
        if rates is not None:
            w_b, a_b = rates
        else:
            w_b = np.zeros(3)
            a_b = -pose.rotation().unrotate(self.gravity)
        return w_b, pose.rotation().matrix() @ a_b + self.gravity


def shift_along_motion(pose: gtsam.Pose3, vel: np.ndarray, w_b: np.ndarray, acc_w: np.ndarray, d: float):
    """A state moved by d seconds along its own motion: rotation by w_b d (body frame),
    position by v d + 1/2 a d^2, velocity by a d."""
    new_pose = gtsam.Pose3(pose.rotation().compose(gtsam.Rot3.Expmap(w_b * d)),
                           pose.translation() + vel * d + 0.5 * acc_w * d * d)
    return new_pose, vel + acc_w * d
