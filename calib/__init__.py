"""Temporal calibration (imported as ``vio_calib``): offline camera-IMU time offset by
cross-correlating gyro and camera rotation rates, with a gate that refuses when the motion
does not excite the offset. Sign convention: t_imu = t_cam + td."""
