"""td-vio: sliding-window visual-inertial odometry on GTSAM that estimates the camera-IMU
time offset online, and the ``vio`` command line. Sign convention everywhere:
t_imu = t_cam + td (camera stamps 12 ms late => td = -12 ms).

One import name, ``vio``; its subpackages are the design's top-level folders, reached
through symlinks in this folder (see pyproject.toml for why):

- ``vio`` (vio/): the estimator, its initialisation, the per-frame pipeline and the CLI;
  ``vio.errors``: the error type every layer raises (a VioError is printed as one sentence).
- ``vio.factors`` (factors/): measurement models and factors: camera projection models,
  the td-aware reprojection residual with its analytic Jacobians, GTSAM IMU helpers. Pure
  functions of their inputs: no I/O, no configuration parsing.
- ``vio.calib`` (calib/): temporal calibration: offline td by cross-correlating gyro and
  camera rotation rates, with a gate that refuses when the motion does not excite it.
- ``vio.datasets`` (datasets/): readers/writers of the sequence folder (shared/FORMATS.md:
  EuRoC ASL layout plus exposure.csv, tracks.csv, sequence.csv), bags, and the simulator
  with injectable timing effects. Knows nothing about estimation.
- ``vio.eval`` (eval/): trajectory metrics (agreeing with evo), error against speed, td
  reports, plots, fixed-vs-online comparison, sweeps, the missing-effect diagnosis.
- ``vio.configs`` (configs/): default.yaml, every option with its unit, and its loader.
"""
import os as _os

# The estimator's dense systems are small (~150 x 150): multi-threaded BLAS only adds
# contention (measured 40x slower Cholesky on a loaded 2-core machine). One thread per
# process; sweeps parallelise over processes instead. Set before numpy loads when possible.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")

__version__ = "0.1.0"
