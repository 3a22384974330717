"""td-vio: the estimator (sliding-window VIO on GTSAM with online camera-IMU time offset)
and the ``vio`` command line. Sign convention everywhere: t_imu = t_cam + td."""
__version__ = "0.1.0"
