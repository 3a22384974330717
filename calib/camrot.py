"""Camera-derived rotation rate between consecutive frames, in the body (IMU) frame.

For each pair of consecutive frames, the matched observations (from tracks.csv, or from a
small pairwise KLT when only images exist) are undistorted with the calibrated camera
(vio.factors.camera.CameraModel.undistort) and the inter-frame rotation is fitted:

* rotation only (orthogonal Procrustes on unit bearings, scipy's Rotation.align_vectors,
  inliers from a RANSAC homography on normalised coordinates, which for a pure rotation is
  H = R) when the translation is negligible, i.e. when the rotation-only residuals are no
  larger than the essential matrix's would be for a pure rotation (there E is degenerate);
* otherwise the essential matrix (cv2.findEssentialMat, USAC_ACCURATE, normalised
  coordinates) decomposed with cv2.decomposeEssentialMat, keeping the rotation of the
  pair nearest the rotation-only fit.

The rotation R maps frame-1 camera coordinates to frame 2 (X2 = R X1), so the camera's
own rotation over the interval is R^T = Exp(omega_C * dt) and omega_C = log(R^T) / dt.
It is rotated into the body frame with the camera's T_BS (omega_B = R_BC omega_C) and
stamped at the interval's midpoint IN THE CAMERA CLOCK (the offset is what we look for).

It must not resample, correlate or decide anything about td (that is td_calib/xcorr).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from vio.errors import VioError
from vio.datasets.types import CameraCalib, CameraFrames, Tracks
from vio.factors.camera import CameraModel

METHOD_NONE, METHOD_ROTATION, METHOD_ESSENTIAL = 0, 1, 2


@dataclass
class CamRates:
    t_mid_s: np.ndarray       # (M,) interval midpoints, camera clock, s
    dt_s: np.ndarray          # (M,) frame interval, s
    omega_B: np.ndarray       # (M,3) rad/s, body frame
    n_inliers: np.ndarray     # (M,) int
    method: np.ndarray        # (M,) METHOD_ROTATION | METHOD_ESSENTIAL
    n_pairs_tried: int = 0

    def __len__(self) -> int:
        return int(self.t_mid_s.shape[0])


@dataclass
class RotFitConfig:
    """Per-pair rotation fit settings.

    min_matches: fewest matched observations (count) for a pair to be used.
    ransac_px: RANSAC inlier threshold (pixels) of the homography and the essential matrix;
        about 4x the per-axis tracking noise (a pair's difference has sqrt(2) times the noise).
    max_residual_ratio: translation is treated as negligible, and the rotation-only fit kept,
        while median(rotation-only residual) / median(Sampson distance to E) over E's inliers
        stays at or below this. For a pure rotation with Gaussian noise the ratio is about
        1.66 / 0.67 = 2.5 whatever the noise level (2-D residual vs 1-D epipolar distance);
        parallax from translation raises it. Measured (150 points, depths 2-8 m, 30 Hz):
        ratio 1.8-2.8 up to 1 cm of translation per frame; above ~3 the essential matrix's
        rotation is the more accurate (2 cm/frame at 0.2 px: rotation-only 0.22 rad/s off,
        essential 0.12; 8 cm: 0.44 against 0.04). cv2.recoverPose alone picked wrong
        solutions at these baselines (errors of several rad/s on the simulated shake).
    max_gap_factor: pairs whose interval exceeds this many times the median frame interval
        (dropped frames) are skipped.
    """
    min_matches: int = 12
    ransac_px: float = 3.0
    max_residual_ratio: float = 3.0
    max_gap_factor: float = 2.5


def _bearings(x: np.ndarray) -> np.ndarray:
    b = np.column_stack([x, np.ones(len(x))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _sampson_px(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, focal_px: float) -> np.ndarray:
    """|Sampson distance| (pixels) of each match to the epipolar geometry E (normalised coords)."""
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2) + 1e-15
    return np.abs(np.sum(h2 * Ex1, axis=1)) / den * focal_px


def fit_rotation(x1: np.ndarray, x2: np.ndarray, focal_px: float,
                 cfg: RotFitConfig = RotFitConfig()) -> tuple[np.ndarray | None, int, int]:
    """Rotation R (X2 = R X1) between two views from normalised coordinates (N,2) each.

    Returns (R or None, n_inliers, method).
    """
    if len(x1) < cfg.min_matches:
        return None, 0, METHOD_NONE
    x1 = np.ascontiguousarray(x1, np.float64)
    x2 = np.ascontiguousarray(x2, np.float64)
    p1, p2 = x1 * focal_px, x2 * focal_px      # so that OpenCV's thresholds are in pixels
    # rotation only: for a pure rotation the normalised-plane homography is R itself; the
    # RANSAC homography gives the inliers, Procrustes on their bearings the rotation
    H, hmask = cv2.findHomography(p1, p2, cv2.RANSAC, cfg.ransac_px, maxIters=500, confidence=0.999)
    if H is None or hmask is None or int(hmask.sum()) < cfg.min_matches:
        return None, 0, METHOD_NONE
    hin = hmask.ravel().astype(bool)
    b1, b2 = _bearings(x1), _bearings(x2)
    R_rot = Rotation.align_vectors(b2[hin], b1[hin])[0].as_matrix()     # b2 ~ R b1
    # essential matrix (OpenCV USAC_ACCURATE: RANSAC with local optimisation)
    E, emask = cv2.findEssentialMat(p1, p2, np.diag([focal_px, focal_px, 1.0]), method=cv2.USAC_ACCURATE,
                                    prob=0.999, threshold=cfg.ransac_px)
    if E is None or E.shape[0] < 3 or emask is None or int(emask.sum()) < cfg.min_matches:
        return R_rot, int(hin.sum()), METHOD_ROTATION
    E = E[:3]
    ein = emask.ravel().astype(bool)
    res_rot = np.arccos(np.clip(np.sum(b2 * (b1 @ R_rot.T), axis=1), -1.0, 1.0)) * focal_px
    ratio = float(np.median(res_rot[ein]) / max(np.median(_sampson_px(E, x1[ein], x2[ein], focal_px)), 1e-9))
    if ratio <= cfg.max_residual_ratio:
        return R_rot, int(hin.sum()), METHOD_ROTATION
    # of E's two rotations (the twisted pair differs by 180 deg) take the one nearest the
    # rotation-only fit; cv2.recoverPose's cheirality vote is unreliable at these baselines
    Ra, Rb, _t = cv2.decomposeEssentialMat(E)
    ang = [np.linalg.norm(Rotation.from_matrix(Rc.T @ R_rot).as_rotvec()) for Rc in (Ra, Rb)]
    return (Ra, Rb)[int(np.argmin(ang))], int(ein.sum()), METHOD_ESSENTIAL


def rate_from_rotation(R: np.ndarray, dt_s: float) -> np.ndarray:
    """Camera angular rate (camera frame, rad/s) from X2 = R X1 over dt_s."""
    return Rotation.from_matrix(R.T).as_rotvec() / dt_s


def _rates_from_pairs(pairs, cam: CameraCalib, cfg: RotFitConfig, progress: bool) -> CamRates:
    """pairs: iterable of (t1_s, t2_s, x1_norm, x2_norm)."""
    model = CameraModel(cam)
    R_BC = np.asarray(cam.T_BS, float)[:3, :3]
    pairs = list(pairs)
    dts = np.array([p[1] - p[0] for p in pairs]) if pairs else np.zeros(0)
    dt_med = float(np.median(dts)) if dts.size else 0.0
    out_t, out_dt, out_w, out_n, out_m = [], [], [], [], []
    for (t1, t2, x1, x2) in tqdm(pairs, desc="camera rotation", unit="pair", disable=not progress, leave=False):
        dt = t2 - t1
        if dt <= 0 or dt > cfg.max_gap_factor * dt_med:
            continue
        R, n_in, meth = fit_rotation(x1, x2, model.focal, cfg)
        if R is None:
            continue
        out_t.append(0.5 * (t1 + t2))
        out_dt.append(dt)
        out_w.append(R_BC @ rate_from_rotation(R, dt))
        out_n.append(n_in)
        out_m.append(meth)
    return CamRates(t_mid_s=np.asarray(out_t, float), dt_s=np.asarray(out_dt, float),
                    omega_B=np.asarray(out_w, float).reshape(-1, 3),
                    n_inliers=np.asarray(out_n, int), method=np.asarray(out_m, int),
                    n_pairs_tried=len(pairs))


def pairs_from_tracks(tracks: Tracks, cam: CameraCalib):
    """Consecutive-frame matches (t1_s, t2_s, x1, x2) in normalised coordinates."""
    model = CameraModel(cam)
    order = np.argsort(tracks.t_ns, kind="stable")
    t_ns = np.asarray(tracks.t_ns)[order]
    ids = np.asarray(tracks.track_id)[order]
    xy = model.undistort(np.asarray(tracks.uv, float)[order])   # one OpenCV call for all
    stamps, start = np.unique(t_ns, return_index=True)
    end = np.append(start[1:], len(t_ns))
    for k in range(len(stamps) - 1):
        a = slice(start[k], end[k])
        b = slice(start[k + 1], end[k + 1])
        _, ia, ib = np.intersect1d(ids[a], ids[b], assume_unique=False, return_indices=True)
        yield (stamps[k] * 1e-9, stamps[k + 1] * 1e-9, xy[a][ia], xy[b][ib])


def pairs_from_images(frames: CameraFrames, cam: CameraCalib, max_corners: int = 200):
    """Consecutive-frame matches from the images by pyramidal KLT (OpenCV) with a
    forward-backward check; points are carried from frame to frame and replenished with
    goodFeaturesToTrack when fewer than half remain. A minimal stand-in for a front end,
    only for sequences without tracks.csv."""
    model = CameraModel(cam)
    win, levels = (21, 21), 3
    prev, prev_t, pts = None, None, None
    for t_ns, path in zip(frames.t_ns, frames.paths):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path is not None else None
        if img is None:
            prev, pts = None, None
            continue
        if prev is not None and pts is not None and len(pts) >= 8:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, winSize=win, maxLevel=levels)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, winSize=win, maxLevel=levels)
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(pts - p0b, axis=2).ravel() < 0.5)
            if ok.sum() >= 8:
                yield (prev_t * 1e-9, int(t_ns) * 1e-9,
                       model.undistort(pts.reshape(-1, 2)[ok]), model.undistort(p1.reshape(-1, 2)[ok]))
            pts = p1[ok].reshape(-1, 1, 2)
        if pts is None or len(pts) < max_corners // 2:
            mask = np.full(img.shape, 255, np.uint8)
            for u, v in (pts.reshape(-1, 2) if pts is not None else []):
                cv2.circle(mask, (int(u), int(v)), 8, 0, -1)
            new = cv2.goodFeaturesToTrack(img, max_corners - (0 if pts is None else len(pts)), 0.01, 8, mask=mask)
            if new is not None:
                pts = new.astype(np.float32) if pts is None else np.vstack([pts, new.astype(np.float32)])
        prev, prev_t = img, int(t_ns)


def camera_rates(seq, cfg: RotFitConfig = RotFitConfig(), progress: bool = False) -> CamRates:
    """Camera-derived body-frame rotation rates of a Sequence (tracks if present, else images)."""
    if seq.tracks is not None and len(seq.tracks) > 0:
        pairs = pairs_from_tracks(seq.tracks, seq.cam)
    elif seq.frames is not None and any(p is not None for p in seq.frames.paths):
        pairs = pairs_from_images(seq.frames, seq.cam)
    else:
        raise VioError("the sequence has neither cam0/tracks.csv nor images, so no camera rotation "
                       "can be measured for calib-td")
    return _rates_from_pairs(pairs, seq.cam, cfg, progress)
