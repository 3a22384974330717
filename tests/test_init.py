"""Tests of vio.init: static and motion (visual-inertial) initialisation against a synthetic
scene with known analytic motion (and, when present, the project simulator)."""
from __future__ import annotations

import vio  # noqa: F401  (first: single-threaded BLAS before numpy loads, see vio/__init__)
import re
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.configs.loader import load_config
from vio.init import motion_init, preintegrate, make_preint_params, static_init
from vio.datasets.types import ImuData

G = 9.81
IMAGE_STILL_PX = load_config(None)["init"]["image_still_px"]   # px, the run's threshold
G_W = np.array([0.0, 0.0, -G])
FOCAL = 460.0
W, H = 752, 480
GYRO_ND, ACCEL_ND = 1.7e-4, 2.0e-3           # noise densities of the synthetic IMU

# camera-to-body: camera z (optical axis) along body x, camera x along -body y, y along -z
R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BS = np.eye(4)
T_BS[:3, :3] = Rotation.from_euler("xyz", [1.0, -2.0, 1.5], degrees=True).as_matrix() @ R_BC
T_BS[:3, 3] = [0.06, -0.03, 0.02]


class Motion:
    """Smooth analytic body motion: position with analytic derivatives, orientation
    R_wb = Rz(yaw) Ry(pitch) Rx(roll) with sinusoidal angles."""

    def __init__(self, translate=True, v0=1.5, sway=True):
        self.translate = translate
        self.v0 = v0
        # hand-held-like sway: accelerations of 2-4.5 m/s^2 make the scale observable in 1 s
        self.pa = np.array([0.3, 0.5, 0.25])      # m
        self.pw = np.array([2.5, 3.0, 2.7])       # rad/s
        self.pph = np.array([0.3, 0.0, 1.0])
        if not sway:
            self.pa = np.zeros(3)
        self.ea = np.array([0.25, 0.12, 0.10])    # yaw, pitch, roll amplitudes, rad
        self.ew = np.array([1.1, 1.9, 2.3])
        self.e0 = np.array([0.4, 0.05, -0.08])

    def p(self, t):
        t = np.asarray(t, float)[..., None]
        if not self.translate:
            return np.zeros(t.shape[:-1] + (3,)) + np.array([1.0, 2.0, 0.5])
        lin = np.array([self.v0, 0.0, 0.0]) * t
        return lin + self.pa * np.sin(self.pw * t + self.pph)

    def v(self, t):
        t = np.asarray(t, float)[..., None]
        if not self.translate:
            return np.zeros(t.shape[:-1] + (3,))
        return np.array([self.v0, 0.0, 0.0]) + self.pa * self.pw * np.cos(self.pw * t + self.pph)

    def a(self, t):
        t = np.asarray(t, float)[..., None]
        if not self.translate:
            return np.zeros(t.shape[:-1] + (3,))
        return -self.pa * self.pw ** 2 * np.sin(self.pw * t + self.pph)

    def R(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        ang = self.e0 + self.ea * np.sin(self.ew * t[:, None])
        return Rotation.from_euler("ZYX", ang).as_matrix()

    def omega_b(self, t, h=1e-5):
        # body angular rate by a central difference of the analytic rotation (error O(h^2))
        Rm, Rp = self.R(np.asarray(t) - h), self.R(np.asarray(t) + h)
        rel = np.einsum("nji,njk->nik", Rm, Rp)
        return Rotation.from_matrix(rel).as_rotvec() / (2 * h)


def make_imu(motion, t_end, rate=200.0, bg=np.zeros(3), ba=np.zeros(3), noise=True, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, t_end, 1.0 / rate)
    R = motion.R(t)
    f = np.einsum("nji,nj->ni", R, motion.a(t) - G_W)
    w = motion.omega_b(t)
    if noise:
        f = f + rng.normal(0, ACCEL_ND * np.sqrt(rate), f.shape)
        w = w + rng.normal(0, GYRO_ND * np.sqrt(rate), w.shape)
    return ImuData(t_ns=np.round(t * 1e9).astype(np.int64), gyro=w + bg, accel=f + ba)


def make_frames(motion, t_frames, n_land=300, px_noise=0.0, seed=1):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(5, 14, n_land), rng.uniform(-6, 8, n_land),
                           rng.uniform(-3, 3, n_land)])
    Rb = motion.R(t_frames)
    pb = motion.p(t_frames)
    obs = []
    for k in range(len(t_frames)):
        R_wc = Rb[k] @ T_BS[:3, :3]
        p_wc = pb[k] + Rb[k] @ T_BS[:3, 3]
        pc = (pts - p_wc) @ R_wc
        z = pc[:, 2]
        xy = pc[:, :2] / np.maximum(z, 1e-9)[:, None]
        uv = xy * FOCAL + [W / 2, H / 2]
        vis = (z > 0.5) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        ids = np.nonzero(vis)[0].astype(np.int64)
        xyv = xy[vis] + rng.normal(0, px_noise / FOCAL, (len(ids), 2))
        obs.append((ids, xyv))
    return obs, pts


def _roll_pitch(R):
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return roll, pitch


# ------------------------------------------------------------------------------- static


def test_static_init_recovers_gravity_and_gyro_bias():
    rng = np.random.default_rng(3)
    R_true = Rotation.from_euler("ZYX", [0.7, -0.05, 0.09]).as_matrix()
    bg = np.array([0.004, -0.012, 0.007])
    n = 400
    f = R_true.T @ -G_W
    imu = ImuData(t_ns=np.arange(n, dtype=np.int64) * 5_000_000,
                  gyro=bg + rng.normal(0, GYRO_ND * np.sqrt(200), (n, 3)),
                  accel=f + rng.normal(0, ACCEL_ND * np.sqrt(200), (n, 3)))
    res = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND)
    assert res is not None
    r, p = _roll_pitch(res.R_wb)
    r0, p0 = _roll_pitch(R_true)
    assert abs(np.rad2deg(r - r0)) < 0.1 and abs(np.rad2deg(p - p0)) < 0.1
    yaw = Rotation.from_matrix(res.R_wb).as_euler("ZYX")[0]
    assert abs(yaw) < 1e-9
    # gravity in the world: R_wb f = +z specific force
    np.testing.assert_allclose(res.R_wb @ f / np.linalg.norm(f), [0, 0, 1], atol=2e-3)
    np.testing.assert_allclose(res.bg, bg, atol=5e-4)
    np.testing.assert_array_equal(res.v_w, np.zeros(3))


def test_static_init_refuses_motion():
    m = Motion()
    imu = make_imu(m, 2.0)
    res, reason = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND, return_reason=True)
    assert res is None and "not still" in reason
    # slow constant turn: still variances but a mean rate too big for a bias
    n = 400
    imu2 = ImuData(t_ns=np.arange(n, dtype=np.int64) * 5_000_000,
                   gyro=np.tile([0.0, 0.0, 0.3], (n, 1)), accel=np.tile([0, 0, G], (n, 1)))
    res, reason = static_init(imu2, 0, imu2.t_ns[-1], GYRO_ND, ACCEL_ND, return_reason=True)
    assert res is None and "bias" in reason


# ------------------------------------------------------------------------ preintegration


def test_preintegration_matches_analytic_motion():
    m = Motion()
    imu = make_imu(m, 2.0, noise=False)
    t0, t1 = 0.5, 0.55
    pim = preintegrate(imu, int(t0 * 1e9), int(t1 * 1e9), make_preint_params(G), np.zeros(3))
    R0, R1 = m.R(t0)[0], m.R(t1)[0]
    dt = t1 - t0
    dR = R0.T @ R1
    dV = R0.T @ (m.v(t1) - m.v(t0) - G_W * dt)
    dP = R0.T @ (m.p(t1) - m.p(t0) - m.v(t0) * dt - 0.5 * G_W * dt * dt)
    assert np.linalg.norm(Rotation.from_matrix(pim.deltaRij().matrix().T @ dR).as_rotvec()) < 1e-5
    np.testing.assert_allclose(pim.deltaVij(), dV, atol=1e-4)
    np.testing.assert_allclose(pim.deltaPij(), dP, atol=1e-5)
    assert abs(pim.deltaTij() - dt) < 1e-12


# ------------------------------------------------------------------------------- motion


def _run_motion(px_noise, imu_noise, bg=np.zeros(3), n_frames=20, translate=True, sway=True,
                seed=0):
    m = Motion(translate=translate, sway=sway)
    t_frames = 0.5 + 0.05 * np.arange(n_frames)
    imu = make_imu(m, t_frames[-1] + 0.5, bg=bg, noise=imu_noise, seed=seed)
    obs, pts = make_frames(m, t_frames, px_noise=px_noise, seed=seed + 1)
    res = motion_init(imu, np.round(t_frames * 1e9).astype(np.int64), obs, T_BS,
                      bg0=np.zeros(3), g_norm=G, n_frames=n_frames, focal_px=FOCAL)
    return m, t_frames, res, pts


def _errors(m, t_frames, res):
    """Errors of res against truth after the 4-DoF gauge of the result (first body at the
    origin, yaw of the first body 0): rotate truth by the same yaw."""
    k = res.frame_indices
    t = t_frames[k]
    Rt = m.R(t)
    yaw0 = Rotation.from_matrix(Rt[0]).as_euler("ZYX")[0]
    Rz = Rotation.from_euler("z", -yaw0).as_matrix()
    p_true = (m.p(t) - m.p(t[0])) @ Rz.T
    v_true = m.v(t) @ Rz.T
    R_true = np.einsum("ij,njk->nik", Rz, Rt)
    p_est = np.array(res.p_wb)
    v_est = np.array(res.v_w)
    R_est = np.array(res.R_wb)
    # scale: length of the estimated path against the true one
    scale_err = np.linalg.norm(p_est[-1]) / np.linalg.norm(p_true[-1]) - 1.0
    rot_err = max(np.linalg.norm(Rotation.from_matrix(a.T @ b).as_rotvec())
                  for a, b in zip(R_est, R_true))
    # gravity direction: angle between estimated and true world z of the body frames
    grav_err = max(np.arccos(np.clip((a.T @ [0, 0, 1]) @ (b.T @ [0, 0, 1]), -1, 1))
                   for a, b in zip(R_est, R_true))
    v_err = np.abs(v_est - v_true).max()
    p_err = np.abs(p_est - p_true).max()
    return dict(scale=scale_err, rot_deg=np.rad2deg(rot_err), grav_deg=np.rad2deg(grav_err),
                v=v_err, p=p_err)


def test_motion_init_noise_free_is_exact():
    m, t, res, _ = _run_motion(px_noise=0.0, imu_noise=False)
    assert res.success, res.reason
    e = _errors(m, t, res)
    print("noise-free", e, res.scale, res.bg)
    assert len(res.frame_indices) == 20
    assert abs(e["scale"]) < 1e-3
    assert e["grav_deg"] < 0.01
    assert e["v"] < 1e-3
    assert e["p"] < 1e-3
    np.testing.assert_allclose(res.bg, 0, atol=1e-4)


def test_motion_init_noisy_with_gyro_bias():
    bg = np.array([0.012, -0.02, 0.015])
    m, t, res, pts = _run_motion(px_noise=0.5, imu_noise=True, bg=bg)
    assert res.success, res.reason
    e = _errors(m, t, res)
    print("noisy", e, res.scale, res.scale_sigma, res.bg, res.reprojection_rms_px)
    assert abs(e["scale"]) < 0.05
    assert e["grav_deg"] < 1.0
    assert e["v"] < 0.1
    np.testing.assert_allclose(res.bg, bg, atol=5e-3)
    # landmarks in the same world frame as the poses
    k0 = t[res.frame_indices[0]]
    yaw0 = Rotation.from_matrix(m.R(k0)[0]).as_euler("ZYX")[0]
    Rz = Rotation.from_euler("z", -yaw0).as_matrix()
    ids = np.array(sorted(res.landmarks))
    est = np.array([res.landmarks[i] for i in ids])
    true = (pts[ids] - m.p(k0)) @ Rz.T
    assert len(ids) > 50
    assert np.median(np.linalg.norm(est - true, axis=1) / np.linalg.norm(true, axis=1)) < 0.05


def test_motion_init_refuses_pure_rotation():
    m, t, res, _ = _run_motion(px_noise=0.5, imu_noise=True, translate=False)
    assert not res.success
    assert "parallax" in res.reason


def test_motion_init_refuses_too_few_frames():
    m, t, res, _ = _run_motion(px_noise=0.0, imu_noise=False, n_frames=3)
    assert not res.success


def test_motion_init_refuses_constant_velocity():
    # straight line at constant speed (turning, but no acceleration): scale unobservable
    m, t, res, _ = _run_motion(px_noise=0.5, imu_noise=True, sway=False)
    assert not res.success
    assert "conditioning" in res.reason


def test_motion_init_refuses_too_few_features():
    m = Motion()
    t_frames = 0.5 + 0.05 * np.arange(20)
    imu = make_imu(m, t_frames[-1] + 0.5)
    obs, _ = make_frames(m, t_frames, n_land=40, px_noise=0.5)
    res = motion_init(imu, np.round(t_frames * 1e9).astype(np.int64), obs, T_BS, focal_px=FOCAL)
    assert not res.success
    assert "too few features" in res.reason


def _two_view_scene(t_cm, rot_deg, px_noise, seed=3):
    """Points 2-5 m in front of camera 0; camera 1 = rotation by rot_deg about a tilted axis
    and a t_cm translation (X_1 = R X_0 + t). Returns x0, x1 (normalised), R, t."""
    rng = np.random.default_rng(seed)
    X0 = np.column_stack([rng.uniform(-2, 2, 150), rng.uniform(-1.5, 1.5, 150),
                          rng.uniform(2, 5, 150)])
    R = Rotation.from_rotvec(np.deg2rad(rot_deg) * np.array([0.3, 0.9, 0.3])
                             / np.linalg.norm([0.3, 0.9, 0.3])).as_matrix()
    t = np.array([0.8, -0.2, 0.55]) * t_cm / 100.0 / np.linalg.norm([0.8, -0.2, 0.55])
    X1 = X0 @ R.T + t
    x0 = X0[:, :2] / X0[:, 2:] + rng.normal(0, px_noise / FOCAL, (150, 2))
    x1 = X1[:, :2] / X1[:, 2:] + rng.normal(0, px_noise / FOCAL, (150, 2))
    return x0, x1, R, t


def test_two_view_with_gyro_rotation_where_the_essential_matrix_is_degenerate():
    # a hand-held shake: 12 deg of rotation, 6 cm of translation (6 px of parallax, the
    # initialiser's least), 0.7 px noise. The essential
    # matrix (five DOF from the images alone) puts most points behind a camera here; with the
    # rotation from the gyro (0.5 deg off: the bias not yet estimated) t is linear and found
    import cv2
    from vio.init import _two_view_gyro
    x0, x1, R, t = _two_view_scene(6.0, 12.0, 0.7)
    thr = 3.0 / FOCAL
    E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=thr)
    n_front = cv2.recoverPose(E[:3], x0, x1, np.eye(3), mask=mask.copy())[0]
    R0 = Rotation.from_rotvec(np.deg2rad(0.5) * np.array([0.0, 0.6, 0.8])).as_matrix() @ R
    out = _two_view_gyro(x0, x1, R0, thr, max_rot_rad=np.deg2rad(5.0))
    assert out is not None
    R_est, t_est, inl = out
    ang_t = np.degrees(np.arccos(np.clip(t_est @ t / np.linalg.norm(t), -1, 1)))
    ang_R = np.degrees(np.linalg.norm(Rotation.from_matrix(R_est.T @ R).as_rotvec()))
    print("essential matrix: points in front", n_front, "of 150; gyro-aided: t off by",
          ang_t, "deg, R off by", ang_R, "deg,", inl.sum(), "inliers")
    assert ang_t < 10.0          # the sign too (an angle near 180 deg fails)
    assert ang_R < 0.25          # the gyro's 0.5 deg corrected by the images
    assert inl.sum() >= 140
    assert n_front < 100         # the degenerate case this solver is for


def test_two_view_with_gyro_rotation_finds_a_forward_translation():
    # ordinary motion (20 cm forward, 3 deg): the same solver agrees with the geometry
    from vio.init import _two_view_gyro
    x0, x1, R, t = _two_view_scene(20.0, 3.0, 0.7, seed=4)
    out = _two_view_gyro(x0, x1, R, 3.0 / FOCAL, max_rot_rad=np.deg2rad(5.0))
    assert out is not None
    ang_t = np.degrees(np.arccos(np.clip(out[1] @ t / np.linalg.norm(t), -1, 1)))
    assert ang_t < 3.0


# --------------------------------------------------------------------- project simulator

from vio.datasets.sim import core as sim_core  # noqa: E402  (a broken simulator must fail, not skip)


def _sim_obs(seq, n):
    from vio.factors.camera import CameraModel
    cam = CameraModel(seq.cam)
    ft = seq.frames.t_ns[:n]
    tr = seq.tracks
    obs = [(tr.track_id[tr.t_ns == t], cam.undistort(tr.uv[tr.t_ns == t])) for t in ft]
    return ft, obs, cam.focal


def _sim_errors(seq, res):
    gt = seq.gt
    idx = np.searchsorted(gt.t_ns, res.frame_t_ns)
    assert np.all(gt.t_ns[idx] == res.frame_t_ns)
    Rg = Rotation.from_quat(gt.q[idx][:, [1, 2, 3, 0]]).as_matrix()
    Rz = Rotation.from_euler("z", -Rotation.from_matrix(Rg[0]).as_euler("ZYX")[0]).as_matrix()
    p_true = (gt.p[idx] - gt.p[idx[0]]) @ Rz.T
    v_true = gt.v[idx] @ Rz.T
    p_est = np.array(res.p_wb)
    scale = float(np.sum(p_est * p_true) / np.sum(p_true * p_true)) - 1.0
    grav = max(np.degrees(np.arccos(np.clip((a.T @ [0, 0, 1]) @ ((Rz @ b).T @ [0, 0, 1]), -1, 1)))
               for a, b in zip(res.R_wb, Rg))
    return dict(scale=scale, grav_deg=grav, v=float(np.abs(np.array(res.v_w) - v_true).max()),
                bg=float(np.abs(res.bg - gt.bg[idx[0]]).max()))


@pytest.mark.parametrize("route,speed,n", [("slalom", 3.4, 20), ("figure8", 3.4, 40)])
def test_motion_init_on_simulator(route, speed, n):
    sim = sim_core.simulate(route=route, speed=speed, duration=n / 20.0 + 1.0,
                            still_start_s=0.0, seed=1)
    seq = sim.seq
    ft, obs, focal = _sim_obs(seq, n)
    res = motion_init(seq.imu, ft, obs, seq.cam.T_BS, n_frames=n, focal_px=focal,
                      gyro_noise_density=seq.imu_calib.gyroscope_noise_density,
                      accel_noise_density=seq.imu_calib.accelerometer_noise_density)
    assert res.success, res.reason
    e = _sim_errors(seq, res)
    print(route, e, res.scale_sigma / res.scale)
    assert abs(e["scale"]) < 0.05
    assert e["grav_deg"] < 1.0
    # worst frame of the window at 3.4 m/s (0.12 m/s seen on the 6 m-cone slalom, seed 1)
    assert e["v"] < 0.15
    assert e["bg"] < 5e-3


def test_motion_init_skips_a_refinement_that_cannot_pass(monkeypatch):
    """The visual-inertial refinement (a GTSAM Levenberg-Marquardt to convergence, most of a
    refused try's CPU) is not run when the scale's relative sigma in its graph at its start is
    above PRECHECK_REFINE_FACTOR x the gate. Here (a 1.4 m/s slalom started in motion, 8
    frames 0.2 s apart: too little acceleration yet) the start is 0.67 against 4 x 0.1: the
    try is refused without the optimiser; run anyway, the refinement refuses it too
    (0.48 > 0.1), from a start sigma above its own."""
    import gtsam
    import vio.init as vinit
    sim = sim_core.simulate(route="slalom", speed=1.4, duration=8 * 4 / 20.0 + 1.0,
                            still_start_s=0.0, seed=1)
    seq = sim.seq
    from vio.factors.camera import CameraModel
    cam = CameraModel(seq.cam)
    ft = seq.frames.t_ns[:32:4]
    tr = seq.tracks
    obs = [(tr.track_id[tr.t_ns == t], cam.undistort(tr.uv[tr.t_ns == t])) for t in ft]
    made = []                                # the refinement's optimisers (not the SfM's)
    real = gtsam.LevenbergMarquardtOptimizer

    def spy(*a):
        if sys._getframe(1).f_code.co_name == "_vi_refine":
            made.append(1)
        return real(*a)

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", spy)

    def attempt():
        return motion_init(seq.imu, ft, obs, seq.cam.T_BS, n_frames=len(ft), focal_px=cam.focal,
                           gyro_noise_density=seq.imu_calib.gyroscope_noise_density,
                           accel_noise_density=seq.imu_calib.accelerometer_noise_density,
                           max_scale_rel_sigma=0.1)

    res = attempt()
    assert not res.success and "before the visual-inertial refinement" in res.reason, res.reason
    assert not made
    start = float(re.search(r"relative sigma ([0-9.]+) >", res.reason).group(1))
    assert start > vinit.PRECHECK_REFINE_FACTOR * 0.1
    monkeypatch.setattr(vinit, "PRECHECK_REFINE_FACTOR", np.inf)
    res = attempt()
    assert made == [1]
    assert not res.success and "from the visual-inertial refinement" in res.reason, res.reason
    refined = float(re.search(r"relative sigma ([0-9.]+) >", res.reason).group(1))
    assert 0.1 < refined < start


def test_static_init_on_simulator():
    sim = sim_core.simulate(route="figure8", speed=2.0, duration=3.0, still_start_s=1.0, seed=2)
    seq = sim.seq
    t0, t1 = sim.truth["still_intervals_ns"][0]
    res = static_init(seq.imu, t0, t1, seq.imu_calib.gyroscope_noise_density,
                      seq.imu_calib.accelerometer_noise_density)
    assert res is not None
    gt = seq.gt
    i = int(np.searchsorted(gt.t_ns, t0))
    R_true = Rotation.from_quat(gt.q[i, [1, 2, 3, 0]]).as_matrix()
    r, p = _roll_pitch(res.R_wb)
    r0, p0 = _roll_pitch(R_true)
    # the accel bias tilts the measured gravity by about |ba_xy| / g: allow that plus 0.05 deg
    tilt = np.degrees(np.linalg.norm(gt.ba[i, :2]) / G) + 0.05
    assert abs(np.degrees(r - r0)) < tilt and abs(np.degrees(p - p0)) < tilt
    np.testing.assert_allclose(res.bg, gt.bg[i], atol=1e-3)
    # and a moving stretch of the same sequence is refused
    assert static_init(seq.imu, t1 + 10**9, t1 + 2 * 10**9, seq.imu_calib.gyroscope_noise_density,
                       seq.imu_calib.accelerometer_noise_density) is None


# ------------------------------------------------------------ static on a vibrating platform


def _parked_imu(seconds=2.0, vib_rms=0.3, vib_hz=120.0, gyro_vib=0.05, bg=(0.05, -0.06, 0.02),
                accel_lowfreq=None, seed=5):
    """A parked IMU (tilted, yaw 0.4) with rotor vibration: narrow-band, random phases,
    sampled at 200 Hz (a 120 Hz vibration aliases to 80 Hz, as on a MEMS without an
    anti-alias filter). accel_lowfreq: (amplitude m/s^2, Hz) of a slow real acceleration."""
    rng = np.random.default_rng(seed)
    n = int(seconds * 200)
    t = np.arange(n) / 200.0
    R = Rotation.from_euler("ZYX", [0.4, 0.03, -0.04]).as_matrix()
    f = R.T @ -G_W
    vib = np.zeros((n, 3))
    gv = np.zeros((n, 3))
    for k in range(5):
        fr = vib_hz + rng.uniform(-3, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        vib += np.sin(2 * np.pi * fr * t[:, None] + ph) * rng.normal(1, 0.1, 3)
        gv += np.sin(2 * np.pi * fr * t[:, None] + ph[::-1]) * rng.normal(1, 0.1, 3)
    vib *= vib_rms / vib.std()
    gv *= gyro_vib / gv.std()
    acc = f + vib + rng.normal(0, ACCEL_ND * np.sqrt(200), (n, 3))
    if accel_lowfreq is not None:
        amp, hz = accel_lowfreq
        acc[:, 0] += amp * np.sin(2 * np.pi * hz * t)
    gyr = np.asarray(bg) + gv + rng.normal(0, GYRO_ND * np.sqrt(200), (n, 3))
    return ImuData(t_ns=np.round(t * 1e9).astype(np.int64), gyro=gyr, accel=acc), R


def test_static_init_accepts_rotor_vibration_and_a_large_gyro_bias():
    # EuRoC V1_01 parked with rotors running: std |a| 0.2-0.3 m/s^2, gyro 0.03-0.08 rad/s,
    # gyro bias 0.08 rad/s. Gravity and the bias only need the low frequencies.
    bg = np.array([0.05, -0.06, 0.02])          # |bg| = 0.08 rad/s
    imu, R = _parked_imu(vib_rms=0.3, gyro_vib=0.06, bg=bg)
    res, reason = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND, return_reason=True,
                              feature_motion_px=0.4, image_still_px=IMAGE_STILL_PX)
    assert res is not None, reason
    r, p = _roll_pitch(res.R_wb)
    r0, p0 = _roll_pitch(R)
    assert abs(np.rad2deg(r - r0)) < 0.2 and abs(np.rad2deg(p - p0)) < 0.2
    np.testing.assert_allclose(res.bg, bg, atol=3e-3)


def test_static_init_refuses_slow_motion_under_vibration():
    # a 0.3 m/s^2, 1 Hz acceleration is motion, whatever the vibration around it
    imu, _ = _parked_imu(vib_rms=0.3, accel_lowfreq=(0.3, 1.0))
    res, reason = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND, return_reason=True)
    assert res is None and "accelerometer not still" in reason
    # and a quiet IMU whose features move is not still either
    imu, _ = _parked_imu(vib_rms=0.0, gyro_vib=0.0)
    res, reason = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND, return_reason=True,
                              feature_motion_px=6.0, image_still_px=IMAGE_STILL_PX)
    assert res is None and "features move" in reason


def test_static_init_bias_along_gravity_keeps_a_parked_start_parked():
    # a 0.2 m/s^2 accelerometer bias: the component along gravity is what a still IMU sees;
    # with it removed, the specific force predicted at rest matches the measured one exactly
    rng = np.random.default_rng(2)
    ba = np.array([0.03, -0.05, 0.19])
    imu, R = _parked_imu(vib_rms=0.0, gyro_vib=0.0)
    imu.accel = imu.accel + ba
    res = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND, ba_along_gravity=True)
    assert res is not None
    f_pred = res.R_wb.T @ -G_W + res.ba
    np.testing.assert_allclose(f_pred, imu.accel.mean(0), atol=2e-3)
    # without it, the residual the zero-velocity test sees is the bias along gravity
    res0 = static_init(imu, 0, imu.t_ns[-1], GYRO_ND, ACCEL_ND)
    assert np.linalg.norm(res0.R_wb.T @ -G_W - imu.accel.mean(0)) > 0.1
    del rng


# ------------------------------------------------------------------------- td search


def _rot_obs(motion, tk, noise_rad, seed=0):
    """Visual body rotations in the first camera frame at the frame instants tk (s), with a
    small random rotation error per frame (the SfM's)."""
    rng = np.random.default_rng(seed)
    Rb = motion.R(tk)
    R_c0 = Rb[0] @ T_BS[:3, :3]
    out = []
    for R in Rb:
        E = Rotation.from_rotvec(rng.normal(0, noise_rad, 3)).as_matrix()
        out.append(R_c0.T @ R @ E)
    return out


@pytest.mark.parametrize("td_ms", [-40.0, -12.0, 25.0])
def test_td_scan_recovers_a_shift_from_rotations(td_ms):
    # camera instants are t_imu - td: frames stamped at tk_cam see the rotation of tk_cam + td
    from vio.init import td_scan
    m = Motion()
    imu = make_imu(m, 4.0, bg=np.array([0.01, -0.02, 0.005]))
    t_true = np.linspace(0.5, 3.0, 12)
    R_c0_b = _rot_obs(m, t_true, np.deg2rad(0.05))
    tk = np.round((t_true - td_ms * 1e-3) * 1e9).astype(np.int64)   # what the frames say
    R_rel = [R_c0_b[i].T @ R_c0_b[i + 1] for i in range(len(tk) - 1)]
    d, sig = td_scan(imu, tk, R_rel, np.zeros(3), 0.06)
    assert abs(d * 1e3 - td_ms) < 1.5, (d, sig)
    assert sig < 5e-3


def test_td_scan_refuses_without_rotational_excitation():
    # a constant turn rate: a time shift looks exactly like no shift (plus a gyro bias)
    from vio.init import td_scan

    class Turn(Motion):
        def R(self, t):
            t = np.atleast_1d(np.asarray(t, float))
            return Rotation.from_euler("z", 0.3 * t[:, None]).as_matrix()

    m = Turn()
    imu = make_imu(m, 4.0)
    t_true = np.linspace(0.5, 3.0, 12)
    R_c0_b = _rot_obs(m, t_true, np.deg2rad(0.05))
    tk = np.round((t_true + 0.02) * 1e9).astype(np.int64)
    R_rel = [R_c0_b[i].T @ R_c0_b[i + 1] for i in range(len(tk) - 1)]
    d, _ = td_scan(imu, tk, R_rel, np.zeros(3), 0.06)
    assert d == 0.0


@pytest.mark.parametrize("td_ms", [-230.0, 150.0])
def test_td_scan_finds_large_offsets(td_ms):
    # a buffered USB camera: stamps 150-250 ms off; coarse 10 ms grid, then fine
    from vio.init import td_scan
    m = Motion()
    imu = make_imu(m, 4.0)
    t_true = np.linspace(0.5, 3.0, 12)
    R_c0_b = _rot_obs(m, t_true, np.deg2rad(0.05))
    R_rel = [R_c0_b[i].T @ R_c0_b[i + 1] for i in range(len(t_true) - 1)]
    tk = np.round((t_true - td_ms * 1e-3) * 1e9).astype(np.int64)
    d, _ = td_scan(imu, tk, R_rel, np.zeros(3), 0.25)
    assert abs(d * 1e3 - td_ms) < 1.5, d


def test_gyro_orientation_lookup_matches_the_preintegration():
    # the td scan's one-pass gyro orientation gives, between any two instants (off the
    # sample grid included), GTSAM's preintegrated rotation of the same piecewise-linear gyro
    from vio.init import _GyroOrientation, preintegrate
    m = Motion()
    bg = np.array([0.01, -0.02, 0.005])
    imu = make_imu(m, 4.0, bg=bg)
    orient = _GyroOrientation(imu, int(0.2e9), int(3.8e9), bg)
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = np.sort(rng.uniform(0.3, 3.7, 2))
        ta, tb = int(a * 1e9) + 1234, int(b * 1e9) + 777
        Ra, Rb = orient.at(np.array([ta, tb]))
        ref = preintegrate(imu, ta, tb, make_preint_params(G), bg).deltaRij().matrix()
        err = Rotation.from_matrix(ref.T @ (Ra.T @ Rb)).magnitude()
        # GTSAM's tangent-space integration is itself ~1e-5 rad off the truth over 3 s
        assert err < 2e-5, (a, b, err)         # 20 urad: 0.01 px at 460 px focal
    # against the true motion (noise-free gyro): the integration itself, not only agreement
    clean = make_imu(m, 4.0, noise=False)
    orient = _GyroOrientation(clean, int(0.2e9), int(3.8e9), np.zeros(3))
    for a, b in ((0.3, 3.6), (1.0, 2.0), (0.5, 0.9)):
        Rt = m.R(np.array([a, b]))
        Ro = orient.at(np.array([int(a * 1e9), int(b * 1e9)]))
        assert Rotation.from_matrix((Rt[0].T @ Rt[1]).T @ (Ro[0].T @ Ro[1])).magnitude() < 5e-6


def test_motion_init_on_a_hand_held_shake():
    # the simulator's shake (2-4 rad/s, 2-3 cm, from the first frame), 12 of the first 20
    # frames: mostly rotation, 6-8 px of rotation-compensated parallax. Before the gyro-aided
    # reference pair and the 0.5 deg triangulation angle it refused ("5 points triangulated
    # from the reference pair")
    sim = sim_core.simulate(route="shake", speed=2.0, duration=2.5, still_start_s=0.0, seed=1)
    seq = sim.seq
    ft, obs, focal = _sim_obs(seq, 20)
    k = np.linspace(0, 19, 12).round().astype(int)
    res = motion_init(seq.imu, ft[k], [obs[i] for i in k], seq.cam.T_BS, n_frames=12,
                      focal_px=focal, min_parallax_px=6.0,
                      gyro_noise_density=seq.imu_calib.gyroscope_noise_density,
                      accel_noise_density=seq.imu_calib.accelerometer_noise_density)
    assert res.success, res.reason
    e = _sim_errors(seq, res)
    assert abs(e["scale"]) < 0.05        # measured 0.016
    assert e["grav_deg"] < 1.0
    assert e["v"] < 0.05
