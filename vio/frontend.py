"""The image front end: corner detection + pyramidal KLT tracking with stable track ids, and
per-feature image velocity in undistorted normalised coordinates (what the td factor needs).

One frame at a time (``KltFrontend.process``) or a whole sequence (``track_sequence``), with
optional tracks.csv output (FORMATS.md) and debug PNGs (tracks + velocity vectors drawn).

Pipeline per frame (the heavy lifting is OpenCV):
  gain normalisation (one global scale, so auto-exposure swings do not break KLT's
  brightness constancy; optional CLAHE and local-mean high-pass) -> forward KLT
  (constant-velocity prediction as initial flow) -> independent backward KLT and
  forward-backward consistency check -> border check -> RANSAC fundamental matrix on
  undistorted points (pixels of a virtual pinhole) -> velocity (xy_k - xy_{k-1}) /
  (t_k - t_{k-1}) as VINS-Mono -> new features (Shi-Tomasi at half resolution with an
  absolute, noise-aware threshold, minimum distance, mask around existing tracks, Foerstner
  sub-pixel refinement that locates both corners and blob centres).

This module does not estimate anything (no poses, no td), takes its options as a dict (the
``frontend`` section of configs/default.yaml, whose defaults it reads: it has none of its
own) and does not parse command-line flags (the lead's CLI wires them).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import time

import cv2
import numpy as np

from vio.errors import SequenceError, VioError
from vio.datasets.types import Tracks

# Configuration: the ``frontend:`` section of configs/default.yaml, where every option is
# documented with its unit; this module has no defaults of its own (one place to change).
def _defaults() -> dict:
    from vio.configs.loader import load_config
    return load_config(None)["frontend"]


# Gain normalisation: the image is scaled so that its mean is _NORM_MEAN grey levels, or less if
# that would push more than 0.5 % of the pixels (1 - _NORM_TOP_QUANTILE) above _NORM_TOP (no new
# saturation); the statistics are taken on every _NORM_STRIDE-th pixel of every _NORM_STRIDE-th
# row (1/16 of the pixels: the mean and a percentile do not need more).
_NORM_MEAN, _NORM_TOP = 110.0, 245.0
_NORM_TOP_QUANTILE = 0.995
_NORM_STRIDE = 4
# KLT (cv2.calcOpticalFlowPyrLK) stops after _LK_MAX_ITER iterations or a step below
# _LK_EPS_PX [px] per pyramid level (OpenCV's usual criteria: sub-pixel steps are noise).
_LK_MAX_ITER, _LK_EPS_PX = 30, 0.01
# a predicted flow that loses more than max(_RETRY_MIN_LOST, _RETRY_FRACTION x tracks) is
# retried from zero flow (each KLT call costs ~1 ms: not worth it for a few lost tracks)
_RETRY_MIN_LOST, _RETRY_FRACTION = 3, 0.1
# Foerstner sub-pixel refinement: gradients within _REFINE_RADIUS_PX [px]; a tracked feature
# may move by at most _TRACK_REFINE_MAX_SHIFT_PX [px] (KLT drift is sub-pixel: a larger
# shift is a different feature), a new one by _DETECT_REFINE_MAX_SHIFT x detect_scale [px]
# (the detector's own localisation error at that scale)
_REFINE_RADIUS_PX = 4
_TRACK_REFINE_MAX_SHIFT_PX = 1.0
_DETECT_REFINE_MAX_SHIFT = 1.5
# the fundamental-matrix RANSAC needs at least 8 pairs (the eight-point algorithm) and is
# run to this confidence that an outlier-free sample was drawn
_FUNDAMENTAL_MIN_PAIRS = 8
_RANSAC_CONFIDENCE = 0.99


def frontend_config(config: dict | None) -> dict:
    """configs/default.yaml's ``frontend`` section updated by ``config`` (that section, or a
    whole config holding one). Unknown keys are an error (a typo must not silently fall back
    to a default)."""
    cfg = _defaults()
    if not config:
        return cfg
    if isinstance(config.get("frontend"), dict):
        config = config["frontend"]
    unknown = sorted(set(config) - set(cfg))
    if unknown:
        raise VioError(f"unknown frontend option(s) {', '.join(unknown)} "
                       f"(known: {', '.join(sorted(cfg))})")
    cfg.update(config)
    if int(cfg["max_features"]) < 1:
        raise VioError("frontend max_features must be at least 1")
    if int(cfg["detect_scale"]) not in (1, 2):
        raise VioError("frontend detect_scale must be 1 (full resolution) or 2 (half resolution)")
    if int(cfg["klt_win_px"]) < 3:
        raise VioError("frontend klt_win_px must be at least 3")
    return cfg

_BLOCK = 3          # Shi-Tomasi structure-tensor block size [px]
_MAX_FIT_PX = 1.0   # sub-pixel refinement accepted when the lines fit the point to this RMS [px]


def noise_sigma(img: np.ndarray) -> float:
    """Sensor noise standard deviation [grey levels] of an image, by Immerkaer's method
    (Laplacian-difference mask, mean absolute response; "Fast noise variance estimation",
    CVIU 1996). Texture raises it a little; that errs on the safe side here."""
    m = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    r = cv2.filter2D(img.astype(np.float32), -1, m, borderType=cv2.BORDER_REPLICATE)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2.0) * np.abs(r).mean() / 6.0)


def _noise_corner_floor(shape, scale: int) -> float:
    """99.9th percentile of the Shi-Tomasi response of pure Gaussian sensor noise, per unit
    noise variance as estimated by noise_sigma, for a full-resolution image of this shape that
    goes through the same pyramid step (scale 2: cv2.pyrDown) as the detector's input. (The
    pyramid correlates the noise, which changes both the response and the estimate.)"""
    rng = np.random.default_rng(12345)
    n = np.clip(np.rint(128.0 + 8.0 * rng.standard_normal(shape)), 0, 255).astype(np.uint8)
    if scale == 2:
        n = cv2.pyrDown(n)
    e = cv2.cornerMinEigenVal(n, _BLOCK)
    return float(np.percentile(e, 99.9)) / noise_sigma(n) ** 2


def refine_subpixel(img: np.ndarray, uv: np.ndarray, radius: int = 4, iters: int = 2,
                    max_shift: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel feature positions by Foerstner's operator: for each point, the least-squares
    point where image gradients are ORTHOGONAL to the ray from it (a corner: cv2.cornerSubPix's
    model) and the one where they are PARALLEL to it (a blob / circular point, which
    cornerSubPix cannot locate); the blob solution is taken when it fits at least 4x better.

    Returns (uv (n,2), fit_px (n,)): fit_px is the gradient-weighted RMS distance [px] of the
    edge (corner) or radial (blob) lines from the point, i.e. how well the point is defined;
    inf where the solution is singular or moved more than max_shift [px] (uv is then the input).
    Hand-written (vectorised over points) because OpenCV has only the corner model."""
    I = np.asarray(img, np.float32)
    H, W = I.shape
    p0 = np.asarray(uv, np.float64).reshape(-1, 2)
    if p0.shape[0] == 0:
        return p0.copy(), np.zeros(0)
    p = p0.copy()
    fit = np.full(p0.shape[0], np.inf)
    o = np.arange(-radius, radius + 1)
    ox, oy = (a.ravel() for a in np.meshgrid(o, o))
    sw2 = 2.0 * (0.6 * radius) ** 2
    for _ in range(iters):
        c = np.round(p).astype(np.int64)
        c[:, 0] = np.clip(c[:, 0], radius + 1, W - radius - 2)
        c[:, 1] = np.clip(c[:, 1], radius + 1, H - radius - 2)
        X, Y = c[:, :1] + ox[None], c[:, 1:] + oy[None]                # (n, P) pixel grid
        gx = 0.5 * (I[Y, X + 1] - I[Y, X - 1])
        gy = 0.5 * (I[Y + 1, X] - I[Y - 1, X])
        w = np.exp(-((X - p[:, :1]) ** 2 + (Y - p[:, 1:]) ** 2) / sw2)
        sol, res = [], []
        for a, b in ((gx, gy), (-gy, gx)):                            # corner, blob
            sxx, sxy, syy = (w * a * a).sum(1), (w * a * b).sum(1), (w * b * b).sum(1)
            proj = a * X + b * Y
            bx, by = (w * a * proj).sum(1), (w * b * proj).sum(1)
            det = sxx * syy - sxy * sxy
            good = det > 1e-9 * np.maximum(sxx + syy, 1e-12) ** 2
            det = np.where(good, det, 1.0)
            q = np.stack([(syy * bx - sxy * by) / det, (sxx * by - sxy * bx) / det], 1)
            r = (w * (a * (X - q[:, :1]) + b * (Y - q[:, 1:])) ** 2).sum(1)
            sol.append(q)
            res.append(np.where(good, r / np.maximum(sxx + syy, 1e-12), np.inf))
        blob = res[1] * 4.0 < res[0]
        q = np.where(blob[:, None], sol[1], sol[0])
        r = np.where(blob, res[1], res[0])
        ok = np.isfinite(r) & (np.linalg.norm(q - p0, axis=1) <= max_shift)
        p = np.where(ok[:, None], q, p)
        fit = np.where(ok, np.sqrt(r), np.inf)
    return p, fit


@dataclass
class FrameTracks:
    """The features of one frame. Rows are features; all arrays share the row order."""
    t_ns: int                 # frame stamp (camera clock)
    track_id: np.ndarray      # (n,) int64, stable over the life of a track
    uv: np.ndarray            # (n,2) float64 raw (distorted) pixels
    xy: np.ndarray            # (n,2) float64 undistorted normalised coordinates (x/z, y/z)
    vel_xy: np.ndarray        # (n,2) float64 d(xy)/dt [1/s] from the previous frame; 0 for new tracks
    age: np.ndarray           # (n,) int64 frames this track has been observed, this one included (1 = new)

    def __len__(self) -> int:
        return int(self.track_id.shape[0])

    @property
    def is_new(self) -> np.ndarray:
        return self.age == 1


class KltFrontend:
    """Tracks features frame by frame. ``process`` must be called with increasing stamps."""

    def __init__(self, camera, config: dict | None = None):
        self.camera = camera
        self.cfg = frontend_config(config)
        c = self.cfg
        w = int(c["klt_win_px"]) | 1
        self._win = (w, w)
        self._levels = int(c["klt_levels"])
        self._lk_crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _LK_MAX_ITER, _LK_EPS_PX)
        self._clahe = (cv2.createCLAHE(float(c["clahe_clip"]), (int(c["clahe_tiles"]),) * 2)
                       if c["clahe"] else None)
        self.width, self.height = int(camera.width), int(camera.height)
        # virtual pinhole for RANSAC: pixels = xy * f + centre, so the threshold is in pixels
        self._f_virtual = float(camera.focal)
        self._c_virtual = np.array([0.5 * self.width, 0.5 * self.height])
        self._next_id = 0
        self._noise_floor: float | None = None
        self._prev_img: np.ndarray | None = None
        self._prev: FrameTracks | None = None
        self._prev_disp = np.zeros((0, 2))           # last pixel displacement per track
        self.counters = {"frames": 0, "detected": 0, "lost_klt": 0, "lost_fb": 0,
                         "lost_border": 0, "lost_ransac": 0}
        self.timing_s = {"preprocess": 0.0, "klt": 0.0, "ransac": 0.0, "detect": 0.0,
                         "undistort": 0.0, "total": 0.0}

    # ------------------------------------------------------------------ steps
    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """Grey uint8 image -> the photometrically normalised image KLT works on."""
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.dtype != np.uint8:
            raise VioError(f"front end expects 8-bit grey images, got dtype {img.dtype}")
        if img.shape[0] != self.height or img.shape[1] != self.width:
            raise VioError(f"image is {img.shape[1]}x{img.shape[0]} px but the camera calibration "
                           f"says {self.width}x{self.height}")
        if self.cfg["normalize"]:
            # Exposure and gain multiply the intensities (I = g * radiance): one global scale,
            # computed from statistics that scale with g themselves (mean, 99.5th percentile),
            # undoes it exactly up to saturation and quantisation. An affine mean/std map would
            # also stretch texture-poor images until their features clip.
            sub = img[::_NORM_STRIDE, ::_NORM_STRIDE]   # statistics from 1/16 of the pixels
            alpha = _NORM_MEAN / max(float(cv2.mean(sub)[0]), 1.0)
            hist = np.bincount(sub.ravel(), minlength=256)
            p995 = float(np.searchsorted(np.cumsum(hist), _NORM_TOP_QUANTILE * sub.size)) + 1.0
            alpha = min(alpha, _NORM_TOP / p995)
            img = cv2.convertScaleAbs(img, alpha=alpha, beta=0.0)
        if self._clahe is not None:
            img = self._clahe.apply(img)
        hp = int(self.cfg["highpass_px"])
        if hp > 0:
            # subtract the local mean: slow shading (vignetting, lighting gradients) carries no
            # position information but pulls a KLT window towards zero motion
            img = cv2.addWeighted(img, 1.0, cv2.blur(img, (hp | 1, hp | 1)), -1.0, 128.0)
        return img

    def _in_border(self, uv: np.ndarray) -> np.ndarray:
        b = float(self.cfg["border_px"])
        return ((uv[:, 0] >= b) & (uv[:, 0] <= self.width - 1 - b)
                & (uv[:, 1] >= b) & (uv[:, 1] <= self.height - 1 - b))

    def _klt(self, img0, img1, p0, p1_init):
        p0 = np.ascontiguousarray(p0, np.float32).reshape(-1, 1, 2)
        flags = 0
        if p1_init is not None:
            p1_init = np.ascontiguousarray(p1_init, np.float32).reshape(-1, 1, 2)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, p1_init, winSize=self._win,
                                             maxLevel=self._levels, criteria=self._lk_crit,
                                             flags=flags)
        return p1.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool)

    def _track(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward KLT with forward-backward check. Returns (new uv, keep mask)."""
        p0 = self._prev.uv
        n = p0.shape[0]
        init = None
        if self.cfg["predict"] and n:
            init = p0 + self._prev_disp
        p1, ok = self._klt(self._prev_img, img, p0, init)
        if init is not None:
            # a wrong prediction (sudden stop or turn) must not lose the tracks: when many fail,
            # retry those from zero flow. (Each KLT call costs ~1 ms, so not for a few.)
            bad = ~ok
            if bad.sum() > max(_RETRY_MIN_LOST, _RETRY_FRACTION * n):
                p1b, okb = self._klt(self._prev_img, img, p0[bad], None)
                p1[bad], ok[bad] = p1b, okb
        self.counters["lost_klt"] += int((~ok).sum())
        inb = self._in_border(p1)
        self.counters["lost_border"] += int((ok & ~inb).sum())
        ok &= inb
        idx = np.flatnonzero(ok)
        if idx.size:
            # backward, initialised by the motion PREDICTION (not at the old points, as
            # VINS-Fusion does: started at the answer, a wrong forward match can come back
            # "consistent"; and not from zero flow, which fails beyond ~20 px per frame)
            back_init = p1[idx] - self._prev_disp[idx] if self.cfg["predict"] else None
            pb, okb = self._klt(img, self._prev_img, p1[idx], back_init)
            fb = okb & (np.linalg.norm(pb - p0[idx], axis=1) <= float(self.cfg["fb_max_err_px"]))
            self.counters["lost_fb"] += int((~fb).sum())
            ok[idx[~fb]] = False
        if self.cfg["refine_tracks"] and self.cfg["subpix"]:
            # KLT drifts a little every frame; a point-like feature (corner or blob centre)
            # is re-located on its own gradients instead, so the drift cannot accumulate
            idx = np.flatnonzero(ok)
            ref, fit = refine_subpixel(img, p1[idx], radius=_REFINE_RADIUS_PX,
                                       max_shift=_TRACK_REFINE_MAX_SHIFT_PX)
            good = fit <= _MAX_FIT_PX
            p1[idx[good]] = ref[good]
        return p1, ok

    def _ransac(self, xy0: np.ndarray, xy1: np.ndarray) -> np.ndarray:
        n = xy0.shape[0]
        if n < max(_FUNDAMENTAL_MIN_PAIRS, int(self.cfg["ransac_min_tracks"])):
            return np.ones(n, bool)
        a = (xy0 * self._f_virtual + self._c_virtual).astype(np.float32)
        b = (xy1 * self._f_virtual + self._c_virtual).astype(np.float32)
        _, inl = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, float(self.cfg["ransac_thresh_px"]),
                                        _RANSAC_CONFIDENCE)
        if inl is None:  # degenerate configuration: keep everything rather than lose all tracks
            return np.ones(n, bool)
        return inl.reshape(-1).astype(bool)

    def _detection_mask(self, uv: np.ndarray, age: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mask for new corners (0 near existing tracks and the border). Also thins existing
        tracks: of two tracks closer than min_distance the younger is dropped (as VINS-Mono)."""
        r = int(round(float(self.cfg["min_distance_px"])))
        b = int(np.ceil(float(self.cfg["border_px"]))) + 1
        mask = np.zeros((self.height, self.width), np.uint8)
        mask[b:self.height - b, b:self.width - b] = 255
        keep = np.zeros(uv.shape[0], bool)
        if r <= 0:
            keep[:] = True
            return mask, keep
        pix = np.round(uv).astype(np.int64)
        px = np.clip(pix[:, 0], 0, self.width - 1)
        py = np.clip(pix[:, 1], 0, self.height - 1)
        for i in np.argsort(-age, kind="stable").tolist():      # oldest first
            if mask[py[i], px[i]] == 0:
                continue
            keep[i] = True
            cv2.circle(mask, (int(pix[i, 0]), int(pix[i, 1])), r, 0, -1)
        return mask, keep

    def _detect(self, img: np.ndarray, mask: np.ndarray, n_want: int) -> np.ndarray:
        if n_want <= 0:
            return np.zeros((0, 2))
        s = int(self.cfg["detect_scale"])
        dmin = float(self.cfg["min_distance_px"])
        src = cv2.pyrDown(img) if s == 2 else img
        if s == 2:
            mask_s = cv2.resize(mask, (src.shape[1], src.shape[0]), interpolation=cv2.INTER_NEAREST)
        else:
            mask_s = mask
        q = self._quality(src, mask_s)
        if q >= 1.0:                 # nothing left in the free area stands out
            return np.zeros((0, 2))
        pts = cv2.goodFeaturesToTrack(src, maxCorners=int(n_want), qualityLevel=q,
                                      minDistance=dmin / s, mask=mask_s, blockSize=_BLOCK)
        if pts is None:
            return np.zeros((0, 2))
        uv = pts.reshape(-1, 2).astype(np.float64)
        if s == 2:
            uv = uv * 2.0 + 0.5      # pyrDown pixel centres -> full-resolution pixels
        if self.cfg["subpix"]:
            ref, fit = refine_subpixel(img, uv, radius=_REFINE_RADIUS_PX,
                                       max_shift=_DETECT_REFINE_MAX_SHIFT * s)
            # a point-like feature (corner or blob centre) gets its refined position; others
            # (edges of texture, flanks of wide blobs) keep the detector's: KLT tracks the patch
            good = fit <= _MAX_FIT_PX
            uv[good] = ref[good]
        ok = self._in_border(uv)
        ok &= mask[np.clip(np.round(uv[:, 1]).astype(int), 0, self.height - 1),
                   np.clip(np.round(uv[:, 0]).astype(int), 0, self.width - 1)] > 0
        return uv[ok]

    def _quality(self, src: np.ndarray, mask: np.ndarray | None = None) -> float:
        """goodFeaturesToTrack's qualityLevel for this image and mask. OpenCV takes it relative
        to the strongest corner INSIDE the mask, so once tracks mask the strong features it
        would accept ever weaker ones; here the threshold is absolute: quality_level x the
        strongest corner of the whole frame, and at least noise_snr x the noise floor."""
        eig = cv2.cornerMinEigenVal(src, _BLOCK)
        e_all = float(cv2.minMaxLoc(eig)[1])
        e_in = float(cv2.minMaxLoc(eig, mask)[1]) if mask is not None else e_all
        if e_in <= 0:
            return 1.0
        thr = float(self.cfg["quality_level"]) * e_all
        snr = float(self.cfg["noise_snr"])
        if snr > 0:
            if self._noise_floor is None:
                self._noise_floor = _noise_corner_floor((self.height, self.width),
                                                        int(self.cfg["detect_scale"]))
            thr = max(thr, snr * self._noise_floor * noise_sigma(src) ** 2)
        return thr / e_in

    # ------------------------------------------------------------------ main entry
    def process(self, t_ns: int, image: np.ndarray) -> FrameTracks:
        """Track into a new frame and top up with new corners. Returns this frame's features."""
        t_start = time.perf_counter()
        t_ns = int(t_ns)
        if self._prev is not None and t_ns <= self._prev.t_ns:
            raise VioError(f"front end: frame stamp {t_ns} ns is not after the previous one "
                           f"({self._prev.t_ns} ns)")
        img = self.preprocess(image)
        t1 = time.perf_counter()
        self.timing_s["preprocess"] += t1 - t_start

        ids = np.zeros(0, np.int64)
        uv = np.zeros((0, 2))
        xy = np.zeros((0, 2))
        vel = np.zeros((0, 2))
        age = np.zeros(0, np.int64)
        disp = np.zeros((0, 2))
        if self._prev is not None and len(self._prev):
            p1, ok = self._track(img)
            t2 = time.perf_counter()
            self.timing_s["klt"] += t2 - t1
            idx = np.flatnonzero(ok)
            xy1 = self.camera.undistort(p1[idx])
            t3 = time.perf_counter()
            self.timing_s["undistort"] += t3 - t2
            inl = self._ransac(self._prev.xy[idx], xy1)
            self.counters["lost_ransac"] += int((~inl).sum())
            idx, xy1 = idx[inl], xy1[inl]
            self.timing_s["ransac"] += time.perf_counter() - t3
            dt = (t_ns - self._prev.t_ns) * 1e-9
            ids = self._prev.track_id[idx]
            uv = p1[idx]
            xy = xy1
            vel = (xy1 - self._prev.xy[idx]) / dt
            age = self._prev.age[idx] + 1
            disp = uv - self._prev.uv[idx]

        t4 = time.perf_counter()
        mask, keep = self._detection_mask(uv, age)
        ids, uv, xy, vel, age, disp = ids[keep], uv[keep], xy[keep], vel[keep], age[keep], disp[keep]
        new_uv = self._detect(img, mask, int(self.cfg["max_features"]) - ids.shape[0])
        if new_uv.shape[0]:
            m = new_uv.shape[0]
            new_ids = np.arange(self._next_id, self._next_id + m, dtype=np.int64)
            self._next_id += m
            self.counters["detected"] += m
            new_xy = self.camera.undistort(new_uv)
            # new tracks are predicted to move like the median of the tracked ones
            med = np.median(disp, axis=0) if disp.shape[0] else np.zeros(2)
            ids = np.concatenate([ids, new_ids])
            uv = np.vstack([uv, new_uv])
            xy = np.vstack([xy, new_xy])
            vel = np.vstack([vel, np.zeros((m, 2))])
            age = np.concatenate([age, np.ones(m, np.int64)])
            disp = np.vstack([disp, np.tile(med, (m, 1))])
        t5 = time.perf_counter()
        self.timing_s["detect"] += t5 - t4

        out = FrameTracks(t_ns=t_ns, track_id=ids.astype(np.int64), uv=uv, xy=xy, vel_xy=vel,
                          age=age.astype(np.int64))
        self._prev, self._prev_img, self._prev_disp = out, img, disp
        self.counters["frames"] += 1
        self.timing_s["total"] += t5 - t_start
        return out

    def ms_per_frame(self) -> dict:
        n = max(self.counters["frames"], 1)
        return {k: 1e3 * v / n for k, v in self.timing_s.items()}


# ---------------------------------------------------------------------- debug drawing
def draw_tracks(image: np.ndarray, ft: FrameTracks, focal_px: float, arrow_s: float = 0.1,
                history: dict | None = None, label: str = "") -> np.ndarray:
    """BGR picture of a frame: features (green = tracked, red = new), their velocity vectors
    (the image motion over ``arrow_s`` seconds, drawn in yellow) and a one-line header."""
    img = np.asarray(image)
    vis = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    for i in range(len(ft)):
        u, v = ft.uv[i]
        p = (int(round(u)), int(round(v)))
        if history is not None:
            trail = history.get(int(ft.track_id[i]))
            if trail is not None and len(trail) > 1:
                cv2.polylines(vis, [np.round(np.asarray(trail)).astype(np.int32).reshape(-1, 1, 2)],
                              False, (255, 128, 0), 1, cv2.LINE_AA)
        new = ft.age[i] == 1
        cv2.circle(vis, p, 3, (0, 0, 255) if new else (0, 220, 0), 1, cv2.LINE_AA)
        if not new:
            d = ft.vel_xy[i] * focal_px * arrow_s
            q = (int(round(u + d[0])), int(round(v + d[1])))
            cv2.arrowedLine(vis, p, q, (0, 230, 255), 1, cv2.LINE_AA, tipLength=0.25)
    txt = (f"{label or f't={ft.t_ns * 1e-9:.3f}s'}  tracks={len(ft)}  new={int((ft.age == 1).sum())}  "
           f"arrows=motion over {arrow_s * 1e3:.0f} ms")
    cv2.putText(vis, txt, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(vis, txt, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return vis


# ---------------------------------------------------------------------- whole sequences
def _image_source(seq, images):
    """index -> uint8 grey image: from ``images`` (dict or callable) or the PNGs of seq.frames."""
    if images is not None:
        if callable(images):
            return images
        return lambda k: images[k]
    paths = seq.frames.paths

    def load(k):
        p = paths[k] if paths is not None and k < len(paths) else None
        if p is None:
            raise VioError(f"frame {k} (t = {int(seq.frames.t_ns[k])} ns) has no image file; "
                           f"the KLT front end needs cam0/data/*.png")
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SequenceError(p, None, "cannot read this image (missing or not a PNG)")
        if img.dtype == np.uint16:  # 16-bit PNG: keep the top 8 bits
            img = (img >> 8).astype(np.uint8)
        return img
    return load


def iter_frames(seq, frontend: "KltFrontend", images=None, progress: bool = True):
    """Yield (frame index, FrameTracks) for every frame of ``seq`` (a vio.datasets Sequence)."""
    get = _image_source(seq, images)
    rng = range(len(seq.frames))
    if progress:
        from tqdm import tqdm
        rng = tqdm(rng, desc="front end", unit="frame")
    for k in rng:
        yield k, frontend.process(int(seq.frames.t_ns[k]), get(k))


def track_sequence(seq, config: dict | None = None, progress: bool = True,
                   debug_dir: str | Path | None = None, debug_every: int = 0,
                   images=None, tracks_csv: str | Path | None = None,
                   return_frames: bool = False, frontend: KltFrontend | None = None):
    """Run the front end over a whole sequence and return a ``Tracks`` table (raw pixels).

    images:     None (read seq.frames.paths), a dict index -> image, or a callable.
    debug_dir:  with debug_every = N > 0, every Nth frame is drawn to debug_dir/frame_XXXXXX.png.
    tracks_csv: also write the table as tracks.csv (FORMATS.md) to this path.
    return_frames: also return the list of FrameTracks (with xy and vel_xy), as (tracks, frames).
    frontend:   an existing KltFrontend to use (its counters and timing can be read afterwards).
    """
    debug_every = int(debug_every or 0)
    if debug_every > 0:
        if debug_dir is None:
            raise VioError("debug frames need a debug directory")
        debug_dir = Path(debug_dir)
        debug_dir.mkdir(parents=True, exist_ok=True)
    get = _image_source(seq, images)
    frames: list[FrameTracks] = []
    history: dict = {}
    t_list, id_list, uv_list = [], [], []
    if frontend is None:
        from vio.factors.camera import CameraModel
        frontend = KltFrontend(CameraModel(seq.cam), config)
    focal = frontend.camera.focal
    for k, ft in iter_frames(seq, frontend, images=get, progress=progress):
        t_list.append(np.full(len(ft), ft.t_ns, np.int64))
        id_list.append(ft.track_id)
        uv_list.append(ft.uv)
        if return_frames:
            frames.append(ft)
        if debug_every > 0:
            alive = set(ft.track_id.tolist())
            history = {i: h[-9:] for i, h in history.items() if i in alive}
            for i, p in zip(ft.track_id.tolist(), ft.uv):
                history.setdefault(i, []).append(p)
            if k % debug_every == 0:
                t_rel = (ft.t_ns - int(seq.frames.t_ns[0])) * 1e-9
                vis = draw_tracks(get(k), ft, focal, history=history,
                                  label=f"frame {k}  t={t_rel:.2f}s")
                cv2.imwrite(str(debug_dir / f"frame_{k:06d}.png"), vis)
    tracks = Tracks(t_ns=np.concatenate(t_list) if t_list else np.zeros(0, np.int64),
                    track_id=np.concatenate(id_list) if id_list else np.zeros(0, np.int64),
                    uv=np.vstack(uv_list) if uv_list else np.zeros((0, 2)))
    if tracks_csv is not None:
        write_tracks_csv(tracks_csv, tracks)
    return (tracks, frames) if return_frames else tracks


def write_tracks_csv(path: str | Path, tracks: Tracks) -> Path:
    """Write a Tracks table as cam0/tracks.csv (FORMATS.md; read back by
    vio.datasets.io.load_tracks_csv). Pixels with 4 decimals (0.1 mpx: far below KLT noise)."""
    from vio.datasets.io import TRACKS_HEADER
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="\n") as f:
        f.write(TRACKS_HEADER + "\n")
        f.writelines(f"{t},{i},{u:.4f},{v:.4f}\n" for t, i, (u, v) in
                     zip(tracks.t_ns.tolist(), tracks.track_id.tolist(), tracks.uv.tolist()))
    return path


def velocities_from_tracks(tracks: Tracks, camera) -> tuple[np.ndarray, np.ndarray]:
    """(xy, vel_xy) for every row of a Tracks table, with the front end's definition:
    vel = (xy_k - xy_{k-1}) / (t_k - t_{k-1}) over consecutive observations of the same track,
    0 for the first observation. Lets a back end fed from tracks.csv use the same velocities."""
    xy = camera.undistort(tracks.uv)
    vel = np.zeros_like(xy)
    order = np.lexsort((tracks.t_ns, tracks.track_id))
    ids, t = tracks.track_id[order], tracks.t_ns[order]
    same = ids[1:] == ids[:-1]
    dt = (t[1:] - t[:-1]) * 1e-9
    d = (xy[order][1:] - xy[order][:-1])
    v = np.zeros_like(xy)
    good = same & (dt > 0)
    v[1:][good] = d[good] / dt[good, None]
    vel[order] = v
    return xy, vel
