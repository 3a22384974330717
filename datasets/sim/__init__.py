"""The simulator: routes, IMU, camera, effects, images (vio simulate)."""
