"""The simulated camera: calibration defaults, projection of landmarks at the exact instant
of each observation (optionally per row for a rolling shutter), visibility, and a tracker
that turns visibility into stable track ids.

Projection goes through vio.factors.camera.CameraModel (OpenCV radial-tangential), the same
model the estimator uses. Camera frame: z along the optical axis, x right, y down. The
default camera looks forward along body x with a few cm of lever arm and a small rotation.
This module adds no noise and writes nothing.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vio.datasets.types import CameraCalib
from vio.factors.camera import CameraModel

WIDTH, HEIGHT = 752, 480
INTRINSICS = (458.654, 457.296, 367.215, 248.375)        # EuRoC cam0 fu, fv, cu, cv
DISTORTION = (-0.283, 0.0740, 0.000194, 1.76e-05)      # EuRoC cam0 k1, k2, p1, p2 (rounded)
MARGIN_PX = 4.0          # observations closer than this to the border are not visible
MIN_DEPTH_M = 0.3
MAX_RANGE_M = 25.0


def default_T_BS() -> np.ndarray:
    """Camera-to-body: optical axis along body x (x_cam = -y_body, y_cam = -z_body), tilted
    2 deg down, 1.5 deg yawed, 0.5 deg rolled, lever arm (8, -3, 5) cm."""
    R_nominal = np.array([[0.0, 0.0, 1.0],
                          [-1.0, 0.0, 0.0],
                          [0.0, -1.0, 0.0]])        # columns: camera axes in the body frame
    tweak = Rotation.from_euler("ZYX", [1.5, 2.0, 0.5], degrees=True).as_matrix()  # body frame
    T = np.eye(4)
    T[:3, :3] = tweak @ R_nominal
    T[:3, 3] = [0.08, -0.03, 0.05]
    return T


def default_calib(rate_hz: float = 20.0, T_BS: np.ndarray | None = None) -> CameraCalib:
    return CameraCalib(T_BS=default_T_BS() if T_BS is None else np.asarray(T_BS, float),
                       resolution=(WIDTH, HEIGHT), intrinsics=np.array(INTRINSICS),
                       distortion_model="radial-tangential", distortion=np.array(DISTORTION),
                       rate_hz=float(rate_hz), camera_model="pinhole")


class Projector:
    """Projects world points at given body states through T_BS (camera-to-body)."""

    def __init__(self, calib: CameraCalib):
        self.model = CameraModel(calib)
        self.calib = calib
        T = np.asarray(calib.T_BS, float)
        self.R_BC = T[:3, :3]
        self.t_BC = T[:3, 3]
        # normalised-radius bound of the image (plus slack): points outside it are never
        # projected, so the distortion polynomial cannot fold far-off points into view
        corners = np.array([[0, 0], [WIDTH - 1, 0], [0, HEIGHT - 1], [WIDTH - 1, HEIGHT - 1]], float)
        xy = self.model.undistort(corners)
        self.r2_max = float((np.linalg.norm(xy, axis=1).max() * 1.15) ** 2)

    def to_cam(self, X: np.ndarray, p_wb: np.ndarray, R_wb: np.ndarray) -> np.ndarray:
        """World points X (N,3) into the camera frame; p_wb (3,) or (N,3), R_wb (3,3) or (N,3,3)."""
        if R_wb.ndim == 2:
            p_b = (X - p_wb) @ R_wb            # R_wb^T (X - p)
        else:
            p_b = np.einsum("nji,nj->ni", R_wb, X - p_wb)
        return (p_b - self.t_BC) @ self.R_BC   # R_BC^T (p_b - t_BC)

    def project_cam(self, Pc: np.ndarray):
        """Camera-frame points -> (uv (N,2), valid (N,) in front, in range, in image)."""
        z = Pc[:, 2]
        ok = (z > MIN_DEPTH_M) & (np.linalg.norm(Pc, axis=1) < MAX_RANGE_M)
        uv = np.full((Pc.shape[0], 2), np.nan)
        if ok.any():
            xy = Pc[ok, :2] / z[ok, None]
            r_ok = (xy ** 2).sum(1) < self.r2_max
            idx = np.flatnonzero(ok)[r_ok]
            uv[idx] = self.model.project(Pc[idx])
            ok[:] = False
            ok[idx] = self.model.in_image(uv[idx], MARGIN_PX)
        return uv, ok


def project_frame(proj: Projector, route, X: np.ndarray, t_mid: float, line_time_s: float = 0.0,
                  tol_px: float = 1e-9, max_iter: int = 30):
    """Project landmarks X at frame instant ``t_mid`` (s, route time, = the instant of row
    H/2). With a rolling shutter (line_time_s > 0) each point is observed at its own row's
    instant t = t_mid + (v - H/2) * line_time_s, solved by fixed-point iteration until the row
    changes by less than ``tol_px``. Returns uv (N,2), visible (N,), t_obs (N,) and depth (N,)."""
    st = route(np.array([t_mid]))
    Pc = proj.to_cam(X, st.p[0], st.R[0])
    uv, ok = proj.project_cam(Pc)
    t_obs = np.full(X.shape[0], t_mid)
    if line_time_s > 0.0:
        # iterate on the candidates visible at mid-frame plus a band around the image (a
        # point just outside at t_mid can be inside at its own row time)
        cand = np.flatnonzero(np.isfinite(uv[:, 0]) | ok)
        cand = cand[np.isfinite(uv[cand, 1])]
        v = uv[cand, 1].copy()
        Xc = X[cand]
        for _ in range(max_iter):
            tc = t_mid + (v - 0.5 * HEIGHT) * line_time_s
            stc = route(tc)
            Pcc = proj.to_cam(Xc, stc.p, stc.R)
            uvc, okc = proj.project_cam(Pcc)
            bad = ~np.isfinite(uvc[:, 1])
            uvc[bad] = uv[cand][bad]
            dv = np.abs(uvc[:, 1] - v)
            v = uvc[:, 1]
            if not np.any(dv[~bad] > tol_px):
                break
        tc = t_mid + (v - 0.5 * HEIGHT) * line_time_s
        uv[:] = np.nan
        ok[:] = False
        uv[cand] = uvc
        ok[cand] = okc & ~bad
        t_obs[cand] = tc
        Pc[cand] = Pcc
    return uv, ok, t_obs, Pc[:, 2]


class Tracker:
    """Stable track ids like a real feature tracker: a landmark keeps its track id while it
    stays visible in consecutive frames; when it leaves the view and comes back it gets a
    new id. At most ``max_tracks`` per frame: continuing tracks are kept, free slots are
    filled with newly visible landmarks in order of a fixed per-landmark priority."""

    def __init__(self, priority: np.ndarray, max_tracks: int = 150):
        self.order = np.argsort(priority, kind="stable")
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        self.max_tracks = int(max_tracks)
        self.active: dict[int, int] = {}    # landmark -> track id
        self.next_id = 0
        self.track_landmark: list[int] = []  # track id -> landmark index

    def step(self, visible: np.ndarray):
        """visible: (L,) bool for this frame -> (landmark indices, track ids), sorted by id."""
        keep = {lm: tid for lm, tid in self.active.items() if visible[lm]}
        free = self.max_tracks - len(keep)
        if free > 0:
            cand = np.flatnonzero(visible)
            cand = cand[np.argsort(self.rank[cand], kind="stable")]
            for lm in cand:
                if free <= 0:
                    break
                lm = int(lm)
                if lm in keep:
                    continue
                keep[lm] = self.next_id
                self.track_landmark.append(lm)
                self.next_id += 1
                free -= 1
        self.active = keep
        items = sorted(keep.items(), key=lambda kv: kv[1])
        lms = np.array([k for k, _ in items], dtype=np.int64)
        tids = np.array([v for _, v in items], dtype=np.int64)
        return lms, tids
