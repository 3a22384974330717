"""Plain typed containers for a sequence: arrays and dataclasses, no behaviour beyond
small conveniences. Times are int64 nanoseconds (``t_ns``) in the clock of the sensor that
wrote them; quaternions are (w, x, y, z) as in EuRoC; T_BS is sensor-to-body, 4x4.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ImuData:
    t_ns: np.ndarray          # (N,) int64, IMU clock
    gyro: np.ndarray          # (N,3) rad/s, sensor frame
    accel: np.ndarray         # (N,3) m/s^2, specific force, sensor frame

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class CameraFrames:
    t_ns: np.ndarray                      # (M,) int64, camera stamps as written
    paths: list                           # M entries: absolute Path to the PNG, or None
    exposure_ns: np.ndarray | None = None  # (M,) int64 from exposure.csv, or None
    counter: np.ndarray | None = None      # (M,) int64 from sequence.csv, or None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class Tracks:
    """Feature observations in the raw (distorted) image, one row per observation."""
    t_ns: np.ndarray          # (K,) int64, the frame stamp the observation belongs to
    track_id: np.ndarray      # (K,) int64
    uv: np.ndarray            # (K,2) float64 pixels

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class CameraCalib:
    T_BS: np.ndarray                         # (4,4) camera-to-body
    resolution: tuple                        # (width, height) px
    intrinsics: np.ndarray                   # (4,) fu, fv, cu, cv
    distortion_model: str = "radial-tangential"   # or "equidistant"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))
    rate_hz: float = 20.0
    camera_model: str = "pinhole"

    @property
    def K(self) -> np.ndarray:
        fu, fv, cu, cv = self.intrinsics
        return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])


@dataclass
class ImuCalib:
    T_BS: np.ndarray = field(default_factory=lambda: np.eye(4))   # IMU-to-body
    rate_hz: float = 200.0
    gyroscope_noise_density: float = 1.6968e-4     # rad/s/sqrt(Hz)
    gyroscope_random_walk: float = 1.9393e-5       # rad/s^2/sqrt(Hz)
    accelerometer_noise_density: float = 2.0e-3    # m/s^2/sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3      # m/s^3/sqrt(Hz)


@dataclass
class GroundTruth:
    """Body (IMU) frame in the world, IMU clock."""
    t_ns: np.ndarray                  # (N,) int64
    p: np.ndarray                     # (N,3) m
    q: np.ndarray                     # (N,4) w,x,y,z
    v: np.ndarray | None = None       # (N,3) m/s, world
    bg: np.ndarray | None = None      # (N,3) rad/s
    ba: np.ndarray | None = None      # (N,3) m/s^2

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass
class Sequence:
    root: Path | None
    imu: ImuData
    frames: CameraFrames
    cam: CameraCalib
    imu_calib: ImuCalib
    tracks: Tracks | None = None
    gt: GroundTruth | None = None
    name: str = ""
    # rejected or repaired inputs by kind, e.g. {"imu0/data.csv:duplicate_stamps_dropped": 3}
    counters: dict = field(default_factory=dict)
    # a td prior carried by the calibration (Kalibr timeshift_cam_imu, same sign as ours), s
    td_prior_s: float | None = None

    def count(self, kind: str, n: int = 1) -> None:
        self.counters[kind] = self.counters.get(kind, 0) + int(n)
