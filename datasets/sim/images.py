"""Synthetic 8-bit grey images for a simulated sequence: every landmark in view is a small
Gaussian blob (bright or dark, size shrinking with distance) on a smooth, low-contrast
background, so a corner/blob tracker can follow it.

Photometry: the mean grey level is proportional to exposure times scene radiance. With
``fixed`` exposure the radiance is constant (level = LEVEL_AT_5MS * exposure / 5 ms). With
``auto`` exposure the scene dims as the auto-exposure lengthens the exposure and the AE only
partly compensates, so the images brighten with exposure as (exposure / 5 ms)^AUTO_GAMMA:
a visible swing that does not saturate the frame. Motion blur: the blobs are averaged over
sub-renders spread across the exposure window (enough sub-renders for ~1 px steps, at most
MAX_SUBFRAMES). A rolling shutter shifts each blob by its row's capture time. Sensor noise:
Gaussian, NOISE_BASE + NOISE_PER_LEVEL * level grey levels.

Rendering is vectorised per frame (separable Gaussians, one np.bincount splat), so a 10 s
20 Hz sequence renders in a few seconds. This module writes no files.
"""
from __future__ import annotations

import cv2
import numpy as np

LEVEL_AT_5MS = 90.0        # mean grey level at 5 ms (fixed exposure) / mid auto exposure
AUTO_GAMMA = 0.35          # auto exposure: level ~ exposure^AUTO_GAMMA
BLOB_CONTRAST = 0.7        # blob peak relative to the background level
SIGMA_PX = (1.2, 3.5)      # blob sigma range, px
MAX_SUBFRAMES = 8
BLUR_STEP_PX = 1.0         # one sub-render per this much image motion during the exposure
NOISE_BASE = 1.0
NOISE_PER_LEVEL = 0.015


def background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Smooth texture around 1.0 (about +-0.1, features ~40 px and larger) with vignetting."""
    small = rng.normal(size=(height // 8 + 2, width // 8 + 2)).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), 3.0)
    tex = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    tex = tex / (np.abs(tex).max() + 1e-9)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((x - width / 2) / (width / 2)) ** 2 + ((y - height / 2) / (height / 2)) ** 2
    vignette = 1.0 - 0.12 * r2
    return (vignette * (1.0 + 0.10 * tex)).astype(np.float32)


def exposure_level(exposure_s: float, mode: str) -> float:
    ratio = exposure_s / 5e-3
    return LEVEL_AT_5MS * (ratio ** AUTO_GAMMA if mode == "auto" else ratio)


def splat(img: np.ndarray, uv: np.ndarray, sigma: np.ndarray, amp: np.ndarray) -> None:
    """Add Gaussian blobs (centres uv (K,2), sigma (K,), peak amp (K,)) into img in place."""
    ok = np.isfinite(uv).all(axis=1)
    uv, sigma, amp = uv[ok], sigma[ok], amp[ok]
    if uv.shape[0] == 0:
        return
    H, W = img.shape
    r = int(np.ceil(3.0 * sigma.max()))
    o = np.arange(-r, r + 1)
    cx = np.rint(uv[:, 0]).astype(np.int64)
    cy = np.rint(uv[:, 1]).astype(np.int64)
    xs = cx[:, None] + o[None, :]                      # (K, P)
    ys = cy[:, None] + o[None, :]
    inv = (1.0 / (2.0 * sigma ** 2))[:, None]
    gx = np.exp(-((xs - uv[:, :1]) ** 2) * inv) * ((xs >= 0) & (xs < W))
    gy = np.exp(-((ys - uv[:, 1:]) ** 2) * inv) * ((ys >= 0) & (ys < H)) * amp[:, None]
    w = (gy[:, :, None] * gx[:, None, :]).ravel()
    idx = (np.clip(ys, 0, H - 1)[:, :, None] * W + np.clip(xs, 0, W - 1)[:, None, :]).ravel()
    img += np.bincount(idx, weights=w, minlength=H * W).reshape(H, W).astype(img.dtype)


def _project_at(rt, proj, X, t):
    """Pixels of X observed at per-point times t (N,) (or one scalar time)."""
    st = rt(np.atleast_1d(t))
    if st.p.shape[0] == 1:
        Pc = proj.to_cam(X, st.p[0], st.R[0])
    else:
        Pc = proj.to_cam(X, st.p, st.R)
    uv = np.full((X.shape[0], 2), np.nan)
    front = Pc[:, 2] > 0.1
    if front.any():
        uv[front] = proj.model.project(Pc[front])
    return uv


def render_frame(rt, proj, world, bg, t_mid: float, exposure_s: float, mode: str, vis, uv_mid,
                 depth, line_time_s: float, rng: np.random.Generator) -> np.ndarray:
    H, W = bg.shape
    level = exposure_level(exposure_s, mode)
    X = world.points[vis]
    row_dt = (uv_mid[:, 1] - 0.5 * H) * line_time_s if line_time_s > 0 else 0.0
    img = np.zeros((H, W), np.float64)
    if X.shape[0]:
        a = _project_at(rt, proj, X, t_mid - 0.5 * exposure_s + row_dt)
        b = _project_at(rt, proj, X, t_mid + 0.5 * exposure_s + row_dt)
        blur = np.nanmax(np.abs(b - a)) if np.isfinite(a).any() else 0.0
        n_sub = int(np.clip(np.ceil(blur / BLUR_STEP_PX), 1, MAX_SUBFRAMES))
        f = proj.model.focal
        sigma = np.clip(f * world.size[vis] / np.maximum(depth, 0.1), *SIGMA_PX)
        amp = BLOB_CONTRAST * world.contrast[vis] / n_sub
        if n_sub == 1:
            subs = [uv_mid]
        else:
            frac = (np.arange(n_sub) + 0.5) / n_sub - 0.5
            subs = [_project_at(rt, proj, X, t_mid + fr * exposure_s + row_dt) for fr in frac]
        uv = np.concatenate(subs)
        splat(img, uv, np.tile(sigma, n_sub), np.tile(amp, n_sub))
    img = level * (bg + img)
    img += rng.normal(0.0, NOISE_BASE + NOISE_PER_LEVEL * level, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_sequence(rt, proj, world, t_route, exposure_ns, frame_obs, mode, rng, line_time_s=0.0,
                    progress: bool = False) -> dict:
    """frame_obs[j] = (visible landmark indices, their uv at the frame, their depth) ->
    {j: (H,W) uint8}, j = index of the written frame."""
    H, W = proj.model.height, proj.model.width
    bg = background(rng, H, W)
    it = range(len(frame_obs))
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="images", unit="frame")
    out = {}
    for j in it:
        vis, uv_mid, depth = frame_obs[j]
        out[j] = render_frame(rt, proj, world, bg, float(t_route[j]), float(exposure_ns[j]) * 1e-9,
                              mode, vis, uv_mid, depth, line_time_s, rng)
    return out
