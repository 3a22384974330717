"""Camera-derived rotation rate between consecutive frames, in the body (IMU) frame.

For each pair of consecutive frames, the matched observations (from tracks.csv, or from a
small pairwise KLT when only images exist) are undistorted with the calibrated camera
(vio_factors.camera.CameraModel.undistort) and the inter-frame rotation is fitted:

* rotation only (orthogonal Procrustes on unit bearings, scipy's Rotation.align_vectors,
  inliers from a RANSAC homography on normalised coordinates, which for a pure rotation is
  H = R) when that already explains the motion to within the pixel noise, i.e. when the
  translation is negligible (there the essential matrix is degenerate);
* otherwise the essential matrix (cv2.findEssentialMat, RANSAC, normalised coordinates)
  and cv2.recoverPose.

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
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from vio_datasets.errors import VioError
from vio_datasets.types import CameraCalib, CameraFrames, Tracks
from vio_factors.camera import CameraModel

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
    ransac_px: RANSAC inlier threshold (pixels, converted to normalised units by 1/focal).
    rotation_only_px: when the rotation-only fit's median residual (pixels) is at most this,
        translation is treated as negligible and the rotation-only fit is kept.
    max_gap_factor: pairs whose interval exceeds this many times the median frame interval
        (dropped frames) are skipped.
    """
    min_matches: int = 12
    ransac_px: float = 1.5
    rotation_only_px: float = 0.8
    max_gap_factor: float = 2.5


def _bearings(x: np.ndarray) -> np.ndarray:
    b = np.column_stack([x, np.ones(len(x))])
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def fit_rotation(x1: np.ndarray, x2: np.ndarray, focal_px: float,
                 cfg: RotFitConfig = RotFitConfig()) -> tuple[np.ndarray | None, int, int]:
    """Rotation R (X2 = R X1) between two views from normalised coordinates (N,2) each.

    Returns (R or None, n_inliers, method).
    """
    n = len(x1)
    if n < cfg.min_matches:
        return None, 0, METHOD_NONE
    thr = cfg.ransac_px / focal_px
    x1 = np.ascontiguousarray(x1, np.float64)
    x2 = np.ascontiguousarray(x2, np.float64)
    # rotation only: for a pure rotation the normalised-plane homography is R itself
    H, mask = cv2.findHomography(x1, x2, cv2.RANSAC, thr, maxIters=500, confidence=0.999)
    if H is not None and mask is not None and int(mask.sum()) >= cfg.min_matches:
        inl = mask.ravel().astype(bool)
        b1, b2 = _bearings(x1), _bearings(x2)
        rot, _ = Rotation.align_vectors(b2[inl], b1[inl])          # b2 ~ R b1
        R = rot.as_matrix()
        # residual over ALL matches (not only the RANSAC inliers): parallax from translation
        # shows up here, outlier tracks (a minority) do not move the median
        res = np.arccos(np.clip(np.sum(b2 * (b1 @ R.T), axis=1), -1.0, 1.0))
        if np.median(res) * focal_px <= cfg.rotation_only_px:
            return R, int(inl.sum()), METHOD_ROTATION
    else:
        R = None
    # translation not negligible: essential-matrix RANSAC for the inliers, then the rotation
    # and translation direction refined together on the Sampson error (scipy least_squares,
    # robust loss), started from the rotation-only fit. OpenCV's recoverPose alone is poorly
    # conditioned at the small baselines of consecutive frames; it is kept as a fallback.
    E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=thr)
    if E is None or E.shape[0] < 3 or mask is None:
        return None, 0, METHOD_NONE
    inl = mask.ravel().astype(bool)
    if int(inl.sum()) < cfg.min_matches:
        return None, int(inl.sum()), METHOD_NONE
    if R is None:
        _n, R, _t, _m = cv2.recoverPose(E[:3], x1, x2, np.eye(3), mask=mask.copy())
    R = refine_rotation_translation(R, x1[inl], x2[inl], thr)
    return R, int(inl.sum()), METHOD_ESSENTIAL


def _sampson(params: np.ndarray, R0: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    R = Rotation.from_rotvec(params[:3]).as_matrix() @ R0
    t = params[3:] / np.linalg.norm(params[3:])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = np.sum(h2 * Ex1, axis=1)
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2) + 1e-15
    return num / den


def refine_rotation_translation(R0: np.ndarray, x1: np.ndarray, x2: np.ndarray, scale: float,
                                rounds: int = 3) -> np.ndarray:
    """Least-squares (R, t) on the Sampson error from R0; t starts at its linear solution
    given R0 (x2^T [t]x R x1 = t . ((R x1) x x2) = 0). Returns the refined R.

    Small baselines make (R, t) ill-conditioned (a sideways translation looks like a yaw),
    so the few outliers that pass RANSAC pull R noticeably: each round drops observations
    beyond 3 robust sigmas (MAD) of the residuals and refits from the current solution.
    """
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    A = np.cross(h1 @ R0.T, h2)
    params = np.concatenate([np.zeros(3), np.linalg.svd(A, full_matrices=False)[2][-1]])
    keep = np.ones(len(h1), bool)
    for _ in range(rounds):
        sol = least_squares(_sampson, params, args=(R0, h1[keep], h2[keep]),
                            loss="soft_l1", f_scale=scale, x_scale="jac", max_nfev=100)
        params = sol.x
        r = np.abs(_sampson(params, R0, h1, h2))
        sigma = 1.4826 * np.median(r[keep])
        new_keep = r <= max(3.0 * sigma, 1e-3 * scale)
        if new_keep.sum() < 8 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return Rotation.from_rotvec(params[:3]).as_matrix() @ R0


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


def pairs_from_images(frames: CameraFrames, cam: CameraCalib, max_corners: int = 300):
    """Consecutive-frame matches from the images by pyramidal KLT with a forward-backward
    check (OpenCV). A minimal stand-in for a front end, only for sequences without tracks."""
    model = CameraModel(cam)
    prev = None
    prev_t = None
    for t_ns, path in zip(frames.t_ns, frames.paths):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path is not None else None
        if img is None:
            prev = None
            continue
        if prev is not None:
            p0 = cv2.goodFeaturesToTrack(prev, max_corners, 0.01, 8)
            if p0 is not None and len(p0) >= 8:
                p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, p0, None, winSize=(21, 21), maxLevel=3)
                p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, p1, None, winSize=(21, 21), maxLevel=3)
                ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(p0 - p0b, axis=2).ravel() < 0.5)
                if ok.sum() >= 8:
                    yield (prev_t * 1e-9, int(t_ns) * 1e-9,
                           model.undistort(p0.reshape(-1, 2)[ok]), model.undistort(p1.reshape(-1, 2)[ok]))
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
