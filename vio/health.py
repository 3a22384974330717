"""Is the estimate still sane? Failure detection after each frame (VINS-Mono's
failureDetection, here with named, configurable limits), and the re-anchoring of a fresh
initialisation onto the trajectory the run had before it failed.

What counts as a failure (config section ``failure``; any one is enough):
  not finite      a NaN or inf anywhere in the pose, velocity, biases or td (every limit
                  below compares with >, which a NaN never passes)
  accel bias      |b_a| > max_accel_bias_m_s2   (VINS-Mono: 2.5 m/s^2)
  gyro bias       |b_g| > max_gyro_bias_rad_s   (VINS-Mono: 1.0 rad/s)
  speed           |v|   > max_speed_m_s          (a saturated accelerometer integrates to
                                                  tens of m/s within half a second)
  jump            the newest pose moved more than max_jump_m / max_rotation_jump_deg from
                  the previous frame's newest pose (VINS-Mono: 5 m, 50 deg)
  td              |td - td at the start| > max_td_change_ms (beyond any offset vio run can
                  find, so the time state ran off with a broken window)
  vision          the window's whitened reprojection RMS (robust, after the chi-square gate;
                  ~1.0 on a sane window, <= 1.3 measured on clean simulated runs) above
                  max_vision_rms in vision_frames consecutive frames. OFF by default: real
                  EuRoC V1_01 reads 5-9 for ten frames at take-off (landmarks triangulated
                  while parked) and recovers alone, where 0.5 s of junk IMU data read 3-4
                  for three frames; junk samples are removed on input instead (vio.preprocess)
Tracking loss alone is not a failure: across a camera blackout the window propagates with
the IMU (measured: a 6 s blackout of a 3.4 m/s slalom costs 50 mm ATE), and it is the jump
or speed test that fires if that goes wrong.

The re-anchoring keeps the trajectory in one frame: a new initialisation has its own yaw
and origin (roll and pitch come from gravity, so they are shared); ``anchor_transform``
returns the rotation about the vertical and the translation that put the new start pose on
the last good state, propagated with the IMU to the new start instant (the position with the
mean of the old and the new velocity when the IMU's velocity there disagrees with the new
initialisation's: the accelerometer data of the span were junk).

This module does no I/O; vio.pipeline calls it.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass
class GoodState:
    """The newest state after a frame that passed the checks."""
    t_state: float
    pose: gtsam.Pose3
    v: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    td: float


def newest_state(est) -> GoodState:
    kf, pose, vel, bias = est.newest_state()
    return GoodState(kf.t_state, pose, vel, bias, float(est.theta()[0]))


def failure_reason(now: GoodState, prev: GoodState | None, td_start: float, fc: dict,
                   vision_bad_frames: int = 0) -> str | None:
    """The first failed check in words, or None when the state is sane. vision_bad_frames:
    how many consecutive frames, this one included, had a vision RMS above max_vision_rms."""
    parts = {"pose": now.pose.matrix(), "velocity": now.v, "bias": now.bias.vector(),
             "td": np.array([now.td])}
    bad = [k for k, a in parts.items() if not np.all(np.isfinite(a))]
    if bad:
        return f"the estimate is not finite ({', '.join(bad)} NaN or inf)"
    ba = float(np.linalg.norm(now.bias.accelerometer()))
    bg = float(np.linalg.norm(now.bias.gyroscope()))
    if ba > fc["max_accel_bias_m_s2"]:
        return f"accelerometer bias {ba:.2f} m/s^2 > {fc['max_accel_bias_m_s2']:g}"
    if bg > fc["max_gyro_bias_rad_s"]:
        return f"gyro bias {bg:.2f} rad/s > {fc['max_gyro_bias_rad_s']:g}"
    sp = float(np.linalg.norm(now.v))
    if sp > fc["max_speed_m_s"]:
        return f"speed {sp:.1f} m/s > {fc['max_speed_m_s']:g}"
    if prev is not None:
        d = now.pose.translation() - prev.pose.translation()
        jump = float(np.linalg.norm(d))
        if jump > fc["max_jump_m"]:
            return f"the pose jumped {jump:.2f} m in one frame (> {fc['max_jump_m']:g})"
        ang = float(np.rad2deg(np.linalg.norm(
            gtsam.Rot3.Logmap(prev.pose.rotation().between(now.pose.rotation())))))
        if ang > fc["max_rotation_jump_deg"]:
            return f"the attitude jumped {ang:.0f} deg in one frame (> {fc['max_rotation_jump_deg']:g})"
    dtd = abs(now.td - td_start) * 1e3
    if dtd > fc["max_td_change_ms"]:
        return f"td moved {dtd:.0f} ms from its start (> {fc['max_td_change_ms']:g})"
    if vision_bad_frames >= int(fc["vision_frames"]):
        return (f"the reprojection RMS stayed above {fc['max_vision_rms']:g} sigma for "
                f"{vision_bad_frames} frames (camera and IMU disagree)")
    return None


def propagate(good: GoodState, imu, params, t1: float) -> gtsam.NavState:
    """The good state carried with the IMU (its bias) to the instant t1 >= good.t_state."""
    state = gtsam.NavState(good.pose, good.v)
    if t1 <= good.t_state:
        return state
    return imu.preintegrate(params, good.bias, good.t_state, t1).predict(state, good.bias)


def carry(good: GoodState, imu_pred: gtsam.NavState, t1: float, v1, tol_m_s: float):
    """Where the good state is at t1, given its IMU propagation imu_pred and v1, the velocity
    the new initialisation measured there (vision-scaled, in the good state's frame): the IMU
    prediction when its velocity is within tol_m_s of v1; else the IMU is not trusted for
    position (junk accelerometer data are the usual cause of the failure) and the position is
    carried with the mean of the two velocities (trapezoid), the attitude staying the gyro's.
    Returns (NavState, "imu" | "mean velocity")."""
    dt = t1 - good.t_state
    v1 = np.asarray(v1, float)
    if dt <= 0 or np.linalg.norm(np.asarray(imu_pred.velocity()) - v1) <= tol_m_s:
        return imu_pred, "imu"
    p = good.pose.translation() + 0.5 * (good.v + v1) * dt
    return gtsam.NavState(imu_pred.pose().rotation(), p, v1), "mean velocity"


def _yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def anchor_transform(R_new: np.ndarray, p_new: np.ndarray, target: gtsam.NavState):
    """(R_a, t_a): a rotation about the world z axis and a translation such that
    R_a @ R_new has the target's yaw and R_a @ p_new + t_a is the target's position (the
    gravity direction, hence roll and pitch, is common to both frames)."""
    Rt = target.pose().rotation().matrix()
    psi = _yaw(Rt) - _yaw(np.asarray(R_new, float))
    c, s = np.cos(psi), np.sin(psi)
    R_a = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t_a = np.asarray(target.pose().translation(), float) - R_a @ np.asarray(p_new, float)
    return R_a, t_a


def reanchor(good: GoodState, imu, params, t1: float, R_new, p_new, v_new, tol_m_s: float):
    """The rigid transform (R_a, t_a, how) that puts a new initialisation's start (R_new,
    p_new, velocity v_new, in its own frame) onto the good state carried to t1 (see carry).
    The yaw comes from the gyro-propagated attitude, common to both ways of carrying, so the
    new velocity is compared in the old frame before the position is chosen."""
    imu_pred = propagate(good, imu, params, t1)
    R_a, _ = anchor_transform(R_new, p_new, imu_pred)
    target, how = carry(good, imu_pred, t1, R_a @ np.asarray(v_new, float), tol_m_s)
    R_a, t_a = anchor_transform(R_new, p_new, target)
    return R_a, t_a, how
