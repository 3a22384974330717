"""The sliding-window visual-inertial estimator with the camera-IMU time offset as a state.

What it does
- Keyframe states X(i) (gtsam.Pose3, body in world), V(i) (velocity), B(i) (IMU bias), one
  per keyframe, linked by GTSAM CombinedImuFactors whose intervals are cut at the keyframe
  instants t_cam + s(theta); when td moves by more than `recut_threshold_ms` the intervals
  are re-cut (VINS-Mono's coarse-to-fine compensation) and the states shifted along their
  own motion, so tens of milliseconds are handled, not only small shifts.
- T(0): the time parameters theta = [td, (k_exposure), (clock drift rate), (line time)],
  shared by the window, with a random walk applied between frames (drift tracking).
  C(0): the camera extrinsic T_bc when the `extrinsics` model is on.
- Landmarks are explicit world points, one variable per track chunk (landmarks.py). Up to
  window.kept_landmarks of them outlive their chunk's first keyframe as points L(k) of the
  dense system and the prior (OpenVINS's SLAM features): a long track stays one point.

Why our own window instead of gtsam.*FixedLagSmoother
- Per-observation Python factors cost ~45 us each to linearise (measured with gtsam 4.3.0),
  which caps a 1,500-observation window near 0.3x real time. Here the reprojection
  Jacobians are computed for all observations at once in numpy and the landmarks are
  eliminated by a block-diagonal Schur complement before a dense solve of the ~150-dim
  keyframe system. GTSAM provides the IMU preintegration, its factors (linearised in C++),
  priors, zero-velocity factors and all manifold retractions.
- The td gate needs the information the window alone has on td (its marginal sigma, which
  sees the correlation with the poses), a by-product of the same dense system.
- Marginalisation is the exact Schur complement of the linearised factors touching the
  oldest keyframe; the result is kept as a dense Gaussian prior (nothing is thrown away).

The parts, one module each (each says what it owns and what it must not touch):
  core.py       the Estimator: values, factors, the frame's add / optimise / marginalise
  window.py     Keyframe and the layout of the dense system (keys -> rows)
  factor_set.py the window's GTSAM factors (IMU, priors, stillness) and their normal equations
  imu_term.py   IMU factors between keyframes, gaps, body rates, shifts along the motion
  recut.py      the re-cut: states and IMU intervals moved when td moves
  vision.py     observations, td-aware reprojection linearised in batch, landmark Schur
  landmarks.py  the chunk table and triangulation
  prior.py      the marginalisation prior and every operation on it
  timemodel.py  theta, its prior, random walk, excitation gate, window-alone td sigma
  steps.py      the clock-step test: the newest frames' own td, the decision, the freeze
  stillness.py  zero-velocity and park-anchor factors
  keyframes.py  the keyframe policy and the start window (how many keyframes are kept)
  solver.py     Levenberg-Marquardt: the iterations, the damped step, marginal covariances
  linalg.py     batched 3x3 inverses, segment sums, the Schur complement
  results.py    the per-frame result, the counters, the stage times

This package does no file I/O and no argument parsing (see vio.pipeline).
"""
from .core import Estimator  # noqa: F401
from .results import Counters, StageTimes, StepResult  # noqa: F401
from .prior import Prior  # noqa: F401
from .timemodel import THETA_NAMES  # noqa: F401
from .steps import ClockSteps  # noqa: F401
from .window import Keyframe  # noqa: F401
