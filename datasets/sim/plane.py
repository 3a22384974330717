"""A tiny renderer of a textured plane seen by a moving camera, with exact ground truth for any
image point, used to test and benchmark the front end (vio.frontend) on its own.

Because the scene is a plane, each frame is a homography of one texture, pushed through the
camera's real distortion (vio.factors.camera.CameraModel) with cv2.remap; the true position of
a tracked point in every frame follows from the first frame's position by the same maps, so
KLT drift and velocity errors are measured exactly. This is not the project's simulator
(vio.datasets.sim.core, next to it): no IMU, no timing effects, no 3D structure; do not use it for
estimation.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vio.datasets.types import CameraCalib


def default_calib(model: str = "radial-tangential") -> CameraCalib:
    """A EuRoC-like 752x480 camera (radtan) or a TUM-VI-like 512x512 fisheye (equidistant)."""
    if model.startswith("equi"):
        return CameraCalib(T_BS=np.eye(4), resolution=(512, 512),
                           intrinsics=np.array([190.98, 190.98, 254.93, 256.90]),
                           distortion_model="equidistant",
                           distortion=np.array([0.0034823, 0.000715, -0.0020532, 0.00020293]))
    return CameraCalib(T_BS=np.eye(4), resolution=(752, 480),
                       intrinsics=np.array([458.654, 457.296, 367.215, 248.375]),
                       distortion_model="radial-tangential",
                       distortion=np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]))


def _rotvec_to_R(w):
    R, _ = cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))
    return R


@dataclass
class PlaneScene:
    """World plane Z = 0 carrying a texture; the camera sits at Z = -depth looking along +Z."""
    camera: object                    # vio.factors.camera.CameraModel
    depth_m: float = 2.0
    extent_m: tuple = (7.0, 5.5)      # texture size on the plane (X, Y)
    texel_m: float = 0.0025
    seed: int = 0
    texture: np.ndarray = field(init=False, repr=False)
    _xy_grid: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        w = int(self.extent_m[0] / self.texel_m)
        h = int(self.extent_m[1] / self.texel_m)
        # multi-scale blurred noise + random bright/dark rectangles: corners at several scales
        tex = np.zeros((h, w), np.float32)
        for sigma, amp in ((40.0, 0.6), (10.0, 0.5), (4.0, 0.35)):
            small = rng.standard_normal((h // 4 + 1, w // 4 + 1)).astype(np.float32)
            small = cv2.GaussianBlur(small, (0, 0), sigma / 4)
            small /= small.std() + 1e-9
            tex += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        for _ in range(int(w * h / 4000)):
            x0, y0 = rng.integers(0, w), rng.integers(0, h)
            sx, sy = rng.integers(8, 40, size=2)
            cv2.rectangle(tex, (int(x0), int(y0)), (int(x0 + sx), int(y0 + sy)),
                          float(rng.normal(0, 1.0)), -1)
        tex = cv2.GaussianBlur(tex, (0, 0), 1.5)
        tex = (tex - tex.min()) / (tex.max() - tex.min())
        self.texture = (0.05 + 0.9 * tex).astype(np.float32)   # radiance in (0, 1)
        cam = self.camera
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
        self._xy_grid = cam.undistort(np.stack([u.ravel(), v.ravel()], 1))

    # ---- poses: world -> camera  x_c = R (X_w - C)
    def pose(self, t_s: float, speed: float = 1.0, rot: float = 1.0):
        """A smooth Lissajous motion parallel to the plane with some rotation; ``speed`` and
        ``rot`` scale translation and rotation rates."""
        a = speed * t_s
        C = np.array([0.6 * np.sin(0.9 * a), 0.4 * np.sin(1.3 * a + 0.5), -self.depth_m + 0.2 * np.sin(0.7 * a)])
        b = rot * t_s
        w = np.array([0.10 * np.sin(1.1 * b), 0.10 * np.sin(0.8 * b + 1.0), 0.2 * np.sin(0.5 * b)])
        return _rotvec_to_R(w), C

    def homography(self, R, C) -> np.ndarray:
        """Plane point (X, Y, 1) -> homogeneous normalised camera coordinates."""
        t = -R @ C
        return np.column_stack([R[:, 0], R[:, 1], t])

    def render(self, R, C, gain: float = 1.0, noise: float = 1.0, blur_px: float = 0.0,
               rng=None) -> np.ndarray:
        """8-bit image: 255 * gain * radiance (saturating) + Gaussian noise (grey levels)."""
        Hi = np.linalg.inv(self.homography(R, C))
        x, y = self._xy_grid[:, 0], self._xy_grid[:, 1]
        # element-wise rather than a (N,3) @ (3,3) matmul: BLAS threads stall on a busy machine
        z = Hi[2, 0] * x + Hi[2, 1] * y + Hi[2, 2]
        X = (Hi[0, 0] * x + Hi[0, 1] * y + Hi[0, 2]) / z
        Y = (Hi[1, 0] * x + Hi[1, 1] * y + Hi[1, 2]) / z
        h, w = self.texture.shape
        mx = (X / self.texel_m + 0.5 * w).reshape(self.camera.height, self.camera.width).astype(np.float32)
        my = (Y / self.texel_m + 0.5 * h).reshape(self.camera.height, self.camera.width).astype(np.float32)
        img = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        if blur_px > 0:
            k = max(3, int(2 * round(blur_px) + 1))
            kern = np.zeros((k, k), np.float32)
            kern[k // 2, :] = 1.0 / k              # horizontal motion blur over k px
            img = cv2.filter2D(img, -1, kern)
        img = 255.0 * gain * img
        if noise > 0:
            rng = rng or np.random.default_rng(0)
            img = img + rng.normal(0.0, noise, img.shape)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def plane_point(self, R, C, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N,2) in the view (R, C) -> plane points (N,2) [m]."""
        xy = self.camera.undistort(uv)
        P = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(self.homography(R, C)).T
        return P[:, :2] / P[:, 2:3]

    def project(self, R, C, XY: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plane points (N,2) -> (distorted pixels (N,2), normalised coordinates (N,2))."""
        P = np.column_stack([XY, np.ones(len(XY))]) @ self.homography(R, C).T
        xy = P[:, :2] / P[:, 2:3]
        uv = self.camera.project(np.column_stack([xy, np.ones(len(xy))]))
        return uv, xy
