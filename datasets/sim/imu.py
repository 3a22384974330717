"""The simulated IMU (body frame = IMU frame) and the ground truth at the IMU rate.

gyro  = omega_body + b_g + n_g
accel = R_wb^T (a_w - g_w) + b_a + n_a,      g_w = (0, 0, -9.81)

White noise per sample has sigma = density * sqrt(rate); each bias does a random walk with
per-step sigma = random_walk * sqrt(dt). Defaults are EuRoC-like and are the numbers written
to imu0/sensor.yaml. The initial biases are N(0, BG0_SIGMA / BA0_SIGMA) per axis unless
``gyro_bias`` / ``accel_bias`` ask for a magnitude (the direction of that same draw) or
explicit components (knobs.parse_bias). With ``noise=False`` the IMU is exact and the biases
are zero, except explicitly requested ones (then constant). ``vibration`` (knobs.Vibration)
adds rotor vibration sampled at the IMU instants to both sensors (not to the gt biases).
This module does not apply timing effects (see effects.py); its stamps are the true instants.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vio.datasets.types import GroundTruth, ImuCalib, ImuData

from .knobs import initial_bias
from .routes import G_W

GYRO_NOISE = 1.7e-4        # rad/s/sqrt(Hz)
GYRO_RW = 1.9e-5           # rad/s^2/sqrt(Hz)
ACCEL_NOISE = 2.0e-3       # m/s^2/sqrt(Hz)
ACCEL_RW = 3.0e-3          # m/s^3/sqrt(Hz)
BG0_SIGMA = 2.0e-3         # initial gyro bias, rad/s per axis
BA0_SIGMA = 2.0e-2         # initial accel bias, m/s^2 per axis


@dataclass
class ImuSim:
    imu: ImuData             # true stamps (effects may restamp a copy)
    gt: GroundTruth
    calib: ImuCalib


def rot_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()          # x, y, z, w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1.0                         # w >= 0 for readability
    return q


def simulate_imu(route, t0_ns: int, rate_hz: float, duration_s: float,
                 rng: np.random.Generator, noise: bool = True, gyro_bias=None, accel_bias=None,
                 vibration=None) -> ImuSim:
    dt_ns = int(round(1e9 / rate_hz))
    n = int(np.floor(duration_s * 1e9 / dt_ns)) + 1
    k = np.arange(n, dtype=np.int64)
    t_ns = t0_ns + k * dt_ns
    t_s = (k * dt_ns).astype(float) * 1e-9           # route time (s since the start)
    st = route(t_s)
    gyro = st.omega_b.copy()
    accel = np.einsum("nji,nj->ni", st.R, st.a - G_W)
    calib = ImuCalib(T_BS=np.eye(4), rate_hz=1e9 / dt_ns,
                     gyroscope_noise_density=GYRO_NOISE, gyroscope_random_walk=GYRO_RW,
                     accelerometer_noise_density=ACCEL_NOISE, accelerometer_random_walk=ACCEL_RW)
    if noise:
        dt = dt_ns * 1e-9
        bg = initial_bias(gyro_bias, rng.normal(0, BG0_SIGMA, 3)) + np.cumsum(
            np.vstack([np.zeros(3), rng.normal(0, GYRO_RW * np.sqrt(dt), (n - 1, 3))]), axis=0)
        ba = initial_bias(accel_bias, rng.normal(0, BA0_SIGMA, 3)) + np.cumsum(
            np.vstack([np.zeros(3), rng.normal(0, ACCEL_RW * np.sqrt(dt), (n - 1, 3))]), axis=0)
        gyro += bg + rng.normal(0, GYRO_NOISE / np.sqrt(dt), (n, 3))
        accel += ba + rng.normal(0, ACCEL_NOISE / np.sqrt(dt), (n, 3))
    else:
        # explicit biases only (constant); a magnitude takes its direction from the same draw
        bg = np.zeros((n, 3))
        ba = np.zeros((n, 3))
        if gyro_bias is not None or accel_bias is not None:
            dg, da = rng.normal(0, BG0_SIGMA, 3), rng.normal(0, BA0_SIGMA, 3)
            if gyro_bias is not None:
                bg[:] = initial_bias(gyro_bias, dg)
            if accel_bias is not None:
                ba[:] = initial_bias(accel_bias, da)
            gyro += bg
            accel += ba
    if vibration is not None:
        vg, va = vibration.sample(t_s)
        gyro += vg
        accel += va
    gt = GroundTruth(t_ns=t_ns.copy(), p=st.p, q=rot_to_quat_wxyz(st.R), v=st.v, bg=bg, ba=ba)
    return ImuSim(ImuData(t_ns=t_ns, gyro=gyro, accel=accel), gt, calib)
