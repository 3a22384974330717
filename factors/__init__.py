"""Measurement models and factors (imported as ``vio_factors``): camera projection models,
the td-aware reprojection residual with its analytic Jacobians, and small helpers around
GTSAM's IMU factors. Pure functions of their inputs: no I/O, no configuration parsing."""
