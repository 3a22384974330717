"""Camera models: pinhole with radial-tangential (plumb-bob) or equidistant (fisheye)
distortion, built on OpenCV's implementations (cv2.projectPoints / cv2.fisheye.*,
cv2.undistortPointsIter). The estimator undistorts each observation once into normalised
image coordinates and works there, so distortion never enters its hot path.
"""
from __future__ import annotations

from typing import Protocol

import cv2
import numpy as np

from vio.errors import VioError


class CameraCalib(Protocol):
    """What a camera model needs of a calibration (vio.datasets.types.CameraCalib has it):
    factors sit below the data readers and never import them."""
    K: np.ndarray
    distortion: np.ndarray
    distortion_model: str
    resolution: tuple


_RADTAN = {"radial-tangential", "radtan", "plumb_bob", "pinhole-radtan"}
_EQUI = {"equidistant", "equi", "fisheye", "kannala-brandt"}


class CameraModel:
    def __init__(self, calib: CameraCalib):
        self.calib = calib
        self.K = calib.K.astype(np.float64)
        model = calib.distortion_model.lower()
        if model in _RADTAN:
            self.kind = "radtan"
            d = np.zeros(5)
            d[: min(5, len(calib.distortion))] = np.asarray(calib.distortion, float)[:5]
            self.D = d
        elif model in _EQUI:
            self.kind = "equidistant"
            d = np.zeros(4)
            d[: min(4, len(calib.distortion))] = np.asarray(calib.distortion, float)[:4]
            self.D = d
        else:
            raise VioError(f"unsupported distortion_model {calib.distortion_model!r} "
                           f"(supported: radial-tangential, equidistant)")
        self.width, self.height = int(calib.resolution[0]), int(calib.resolution[1])

    @property
    def focal(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Points in the camera frame (N,3), z > 0, to distorted pixels (N,2)."""
        p = np.ascontiguousarray(np.asarray(p_cam, np.float64).reshape(-1, 1, 3))
        if p.shape[0] == 0:
            return np.zeros((0, 2))
        z = np.zeros(3)
        if self.kind == "radtan":
            uv, _ = cv2.projectPoints(p, z, z, self.K, self.D)
        else:
            uv, _ = cv2.fisheye.projectPoints(p, z, z, self.K, self.D)
        return uv.reshape(-1, 2)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N,2) to normalised image coordinates (N,2) (x/z, y/z)."""
        pts = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 1, 2))
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        if self.kind == "radtan":
            xy = cv2.undistortPointsIter(pts, self.K, self.D, None, None, crit)
        else:
            xy = cv2.fisheye.undistortPoints(pts, self.K, self.D, criteria=crit)
        return xy.reshape(-1, 2)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv).reshape(-1, 2)
        return ((uv[:, 0] >= margin) & (uv[:, 0] <= self.width - 1 - margin)
                & (uv[:, 1] >= margin) & (uv[:, 1] <= self.height - 1 - margin))
