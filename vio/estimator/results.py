"""What the estimator reports: the per-frame result, the counters of what it rejected and
did, and the CPU time per stage. Plain records; the core fills them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StepResult:
    t_state: float
    td: float
    sigma: float
    excitation: float
    status: str
    theta: np.ndarray
    theta_sigma: np.ndarray
    pose_cov: np.ndarray | None = None   # (6,6) newest keyframe, [rot, trans], body frame
    pose: np.ndarray | None = None       # (4,4) the newest keyframe's pose (world from body) that
                                         # pose_cov belongs to: the estimate at this frame
    vision_rms: float = float("nan")     # whitened (robust) RMS of the window's reprojection
                                         # residuals at the last linearisation (~1 when sane)


@dataclass
class Counters:
    obs_rejected_chi2: int = 0
    obs_rejected_depth: int = 0     # before the solve: the landmark is at or behind the camera plane
    obs_unused_pending: int = 0
    chunks_rejected_depth: int = 0
    obs_rejected_triangulation: int = 0   # the worst observation of a new point that did not fit its rays (then triangulated again)
    chunks_consumed: int = 0
    landmarks_kept: int = 0         # chunks that outlived their first keyframe (window.kept_landmarks)
    landmarks_retired: int = 0      # ... and left the prior once no window frame saw them
    recuts: int = 0
    frames_dropped_not_keyframe: int = 0
    satellites: int = 0              # of them, frames whose observations stayed (window.satellites)
    frames_propagated: int = 0      # ... of them not solved, IMU-propagated (window.max_iterations_not_keyframe 0)
    static_intervals: int = 0
    frames_td_window: int = 0       # solves after which the window kept window.td_size keyframes (td poorly known)
    td_held_constant_velocity: int = 0  # solves whose window pinned td but the IMU read constant velocity: held (td.excitation_imu_spread)
    lm_iterations: int = 0
    lm_tries_refused: int = 0       # damped steps that raised the cost (lambda x 10, tried again)
    clock_steps: int = 0


@dataclass
class StageTimes:
    preintegration: float = 0.0
    linearise_optimise: float = 0.0
    marginalise: float = 0.0
    bookkeeping: float = 0.0

    def as_dict(self):
        return {k: round(v, 4) for k, v in self.__dict__.items()}
