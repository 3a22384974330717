"""td-vio: the estimator (sliding-window VIO on GTSAM with online camera-IMU time offset)
and the ``vio`` command line. Sign convention everywhere: t_imu = t_cam + td."""
import os as _os

# The estimator's dense systems are small (~150 x 150): multi-threaded BLAS only adds
# contention (measured 40x slower Cholesky on a loaded 2-core machine). One thread per
# process; sweeps parallelise over processes instead. Set before numpy loads when possible.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")

__version__ = "0.1.0"
