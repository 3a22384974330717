"""The td-aware reprojection residual, vectorised over observations, with analytic
Jacobians (the estimator's hot path; checked against numerical derivatives in tests).

Residual of observation i (landmark l seen in keyframe f), in undistorted normalised image
coordinates (the estimator undistorts measurements once, so distortion never appears here):

    P_b = R_wb^T (P_w - p_wb)              landmark in the body frame at the state instant
    P_c = R_bc^T (P_b - p_bc)              ... in the camera frame (T_bc = cam0 T_BS)
    r_i = pi(P_c) - z_i + (c_i . theta - s_lin_i) * v_i

theta are the time parameters (td first, then optional exposure slope k, clock-drift rate,
rolling-shutter line time); c_i their per-observation coefficients (1, exposure_s,
t - t_ref, row - H/2). The keyframe state sits at t_cam + s_lin; the image was captured at
t_cam + c.theta (t_imu = t_cam + td), so the feature, moving at image velocity v_i, was seen
(c.theta - s_lin) seconds away from the state instant: z(state) = z - (c.theta - s_lin) v
(Qin & Shen 2018, as VINS-Mono's ``pts_i - (td - td_i) * velocity_i``). Hence
d r / d td = +v_i. (Written as z(td) = z + (td - td_lin) * v_img with v_img the velocity
of the *correction*, i.e. -v, this is the same statement.)

Perturbations follow GTSAM's Pose3 retract: T <- T * Exp([dw, dt]) for the body pose and
for the camera extrinsic T_bc, so these Jacobians can be mixed with GTSAM's IMU factors.
This module must not do I/O, keep state or know about windows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (n,3) arrays (np.cross's generic path is ~3x slower on these)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass
class ReprojectionLinearisation:
    r: np.ndarray        # (N,2) unwhitened residual, normalised coordinates
    J_pose: np.ndarray   # (N,2,6) wrt body pose [dw, dt] of the observing keyframe
    J_point: np.ndarray  # (N,2,3) wrt world landmark
    J_theta: np.ndarray  # (N,2,n_theta) wrt time parameters
    J_ext: np.ndarray | None  # (N,2,6) wrt camera extrinsic T_bc [dw, dt], if asked
    depth: np.ndarray    # (N,) z of the point in the camera frame


def reprojection(R_wb: np.ndarray, p_wb: np.ndarray, R_bc: np.ndarray, p_bc: np.ndarray,
                 P_w: np.ndarray, z: np.ndarray, v: np.ndarray, coeff: np.ndarray,
                 s_lin: np.ndarray, theta: np.ndarray, want_jacobians: bool = True,
                 want_ext: bool = False) -> ReprojectionLinearisation:
    """All arrays are per observation: R_wb (N,3,3), p_wb (N,3), P_w (N,3), z (N,2),
    v (N,2) image velocity [1/s], coeff (N,n_theta), s_lin (N,); R_bc (3,3), p_bc (3,),
    theta (n_theta,)."""
    d = P_w - p_wb
    P_b = np.einsum("nji,nj->ni", R_wb, d)          # R_wb^T d
    P_c = (P_b - p_bc) @ R_bc                       # R_bc^T (P_b - p_bc), row form
    zc = P_c[:, 2]
    inv_z = 1.0 / zc
    proj = P_c[:, :2] * inv_z[:, None]
    shift = coeff @ theta - s_lin                   # seconds
    r = proj - z + shift[:, None] * v
    if not want_jacobians:
        return ReprojectionLinearisation(r, None, None, None, None, zc)
    n = P_w.shape[0]
    # d pi / d P_c = inv_z [[1, 0, -x], [0, 1, -y]]; its rows times R_bc^T are the rows of
    # d r / d P_b: inv_z (R_bc[:, k] - x_k R_bc[:, 2]) for k = 0, 1
    Jc_b = np.empty((n, 2, 3))
    Jc_b[:, 0] = inv_z[:, None] * (R_bc[:, 0][None] - proj[:, 0:1] * R_bc[:, 2][None])
    Jc_b[:, 1] = inv_z[:, None] * (R_bc[:, 1][None] - proj[:, 1:2] * R_bc[:, 2][None])
    J_pose = np.empty((n, 2, 6))
    # dP_b/ddw = [P_b]x, and a row a times [p]x is (a x p)
    J_pose[:, 0, :3] = _cross(Jc_b[:, 0], P_b)
    J_pose[:, 1, :3] = _cross(Jc_b[:, 1], P_b)
    J_pose[:, :, 3:] = -Jc_b                        # dP_b/ddt = -I
    # Jc_b @ R_wb^T: row a -> R_wb a (three fused multiply-adds: einsum or a batched matmul
    # of thousands of 3x3 products is several times slower)
    J_point = np.empty((n, 2, 3))
    for k in range(2):
        a = Jc_b[:, k]
        J_point[:, k] = R_wb[:, :, 0] * a[:, 0:1] + R_wb[:, :, 1] * a[:, 1:2] + R_wb[:, :, 2] * a[:, 2:3]
    J_theta = v[:, :, None] * coeff[:, None, :]
    J_ext = None
    if want_ext:
        J_proj = np.zeros((n, 2, 3))
        J_proj[:, 0, 0] = inv_z
        J_proj[:, 1, 1] = inv_z
        J_proj[:, 0, 2] = -proj[:, 0] * inv_z
        J_proj[:, 1, 2] = -proj[:, 1] * inv_z
        J_ext = np.empty((n, 2, 6))
        J_ext[:, 0, :3] = _cross(J_proj[:, 0], P_c)   # dP_c/dphi = [P_c]x
        J_ext[:, 1, :3] = _cross(J_proj[:, 1], P_c)
        J_ext[:, :, 3:] = -J_proj                   # dP_c/drho = -I
    return ReprojectionLinearisation(r, J_pose, J_point, J_theta, J_ext, zc)
