"""Offline td calibration (issue 7): lag sign on the hand-checkable toy, equal-window NCC,
sub-sample refinement on a 3-tone shake, camera rotation rates from tracks, the refusal
gate, and end to end on simulated sequences (shake: value; corridor, still: refused).
Sign convention: t_imu = t_cam + td (camera stamps late by d => td = -d)."""
from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.calib import xcorr
from vio.calib.camrot import (METHOD_ESSENTIAL, METHOD_ROTATION, CamRates, camera_rates,
                              fit_rotation, rate_from_rotation)
from vio.calib.td_calib import calibrate_td, calibrate_td_from_rates, initial_td_from_calib
from vio.datasets.types import (CameraCalib, CameraFrames, ImuCalib, ImuData, Sequence, Tracks)
from vio.factors.camera import CameraModel

IMU_HZ, CAM_HZ = 400.0, 30.0


# ------------------------------------------------------------------ the toy and the NCC
def test_toy_lag_sign_camera_one_sample_late():
    g = np.array([0, 1, 2, 1, 0.])
    c = np.array([0, 0, 1, 2, 1.])       # c[n] = g[n - 1]: the camera is one sample late
    lags, ncc, m = xcorr.ncc_equal_window(g, c, max_lag=1)
    assert list(lags) == [-1, 0, 1]
    np.testing.assert_allclose(ncc, [-1.0, 0.0, 1.0], atol=1e-12)   # by hand: c[1:4]=[0,1,2]
    assert m == 3
    k = int(lags[np.argmax(ncc)])
    assert k == +1
    dt = 1 / IMU_HZ
    assert xcorr.td_from_lag(k, dt) == pytest.approx(-dt)           # td = -1 sample period
    x = xcorr.xcorr_peak(g, c, 1)
    assert x.k_int == 1 and x.at_limit                               # the gate would refuse


def test_equal_window_length_at_every_lag():
    rng = np.random.default_rng(3)
    n, L = 300, 25
    g = np.cumsum(rng.normal(size=n))          # non-stationary: unequal windows would differ
    c = np.roll(g, 7) + rng.normal(0, 0.3, n)
    lags, ncc, m = xcorr.ncc_equal_window(g, c, L)
    assert m == n - 2 * L
    for k, r in zip(lags, ncc):
        cw = c[L:n - L]
        gw = g[L - k:n - L - k]
        assert cw.size == gw.size == m                               # the same length at every lag
        assert r == pytest.approx(np.corrcoef(cw, gw)[0, 1], abs=1e-9)
    assert lags[np.argmax(ncc)] == 7
    # zero-mean normalised: offset and scale of either signal do not matter
    _, ncc2, _ = xcorr.ncc_equal_window(3.0 * g - 5.0, 0.2 * c + 9.0, L)
    np.testing.assert_allclose(ncc2, ncc, atol=1e-9)


def test_parabolic_refinement_exact_on_a_parabola():
    x = np.array([-1.0, 0.0, 1.0])
    y = 0.9 - 0.4 * (x - 0.3) ** 2
    d, v = xcorr.parabolic_peak(*y)
    assert d == pytest.approx(0.3) and v == pytest.approx(0.9)


def test_overlap_grid_never_extrapolates():
    ta = np.linspace(0.0, 10.0, 4001)
    tb = np.linspace(0.37, 12.0, 300)
    grid = xcorr.overlap_grid(ta, tb, 400.0)
    assert grid[0] >= 0.37 and grid[-1] <= 10.0 and np.allclose(np.diff(grid), 1 / 400)
    with pytest.raises(ValueError):
        xcorr.resample(tb, np.zeros_like(tb), np.array([0.1, 0.2]))


# ------------------------------------------------------------ 3-tone shake, rate level
AMP = np.array([1.0, 0.8, 0.6])      # rad/s
FREQ = np.array([1.3, 3.7, 7.1])     # Hz, one tone per body axis
PHASE = np.array([0.2, 1.0, 2.1])


def _omega(t):
    return AMP * np.sin(2 * np.pi * FREQ * t[:, None] + PHASE)


def _mean_omega(t0, t1):
    """Analytic mean of _omega over [t0, t1]: what a frame-to-frame rotation measures."""
    w = 2 * np.pi * FREQ
    return AMP * (np.cos(w * t0[:, None] + PHASE) - np.cos(w * t1[:, None] + PHASE)) / (w * (t1 - t0)[:, None])


def _three_tone_rates(late_s, duration=20.0, seed=1, scale=1.0):
    rng = np.random.default_rng(seed)
    ti = np.arange(0.0, duration, 1 / IMU_HZ)
    gyro = scale * _omega(ti) + rng.normal(0, 0.01, (ti.size, 3))
    tc = np.arange(0.0, duration, 1 / CAM_HZ)                 # true capture instants
    t0, t1 = tc[:-1], tc[1:]
    wc = scale * _mean_omega(t0, t1) + rng.normal(0, 0.02, (t0.size, 3))
    cam = CamRates(t_mid_s=0.5 * (t0 + t1) + late_s,           # stamps late by late_s
                   dt_s=t1 - t0, omega_B=wc, n_inliers=np.full(t0.size, 100),
                   method=np.full(t0.size, METHOD_ROTATION), n_pairs_tried=t0.size)
    return ti, gyro, cam


@pytest.mark.parametrize("signal", ["norm", "best_axis", "auto"])
def test_three_tone_shake_camera_12ms_late(signal):
    ti, gyro, cam = _three_tone_rates(0.012)
    r = calibrate_td_from_rates(ti, gyro, cam, max_lag_ms=100, signal=signal)
    assert not r.refused, r.reason
    assert r.grid_hz == pytest.approx(IMU_HZ)
    assert abs(r.td_s - (-0.012)) < 0.5e-3
    assert abs(r.td_s - (-0.012)) < 0.1e-3            # measured: 0.02-0.03 ms
    # the integer peak alone is stuck on the 2.5 ms grid: -12.5 ms, 0.5 ms off
    assert r.td_integer_s == pytest.approx(-0.0125, abs=1e-9)
    assert abs(r.td_integer_s - (-0.012)) > 5 * abs(r.td_s - (-0.012))
    assert r.rho > 0.95 and r.prominence > 0.5


def test_three_tone_camera_early_gives_positive_td():
    ti, gyro, cam = _three_tone_rates(-0.0337)
    r = calibrate_td_from_rates(ti, gyro, cam)
    assert not r.refused and r.td_s == pytest.approx(0.0337, abs=0.3e-3)


# ------------------------------------------------------------------- the gate (rates)
def test_gate_refuses_no_rotation():
    ti, gyro, cam = _three_tone_rates(0.012, scale=0.0)     # noise only
    r = calibrate_td_from_rates(ti, gyro, cam)
    assert r.refused and r.td_s is None and "too little rotation" in r.reason


def test_gate_refuses_offset_beyond_the_search_range():
    ti, gyro, cam = _three_tone_rates(0.080)
    r = calibrate_td_from_rates(ti, gyro, cam, max_lag_ms=40)
    assert r.refused and r.td_s is None
    assert "lag limit" in r.reason or "second peak" in r.reason
    ok = calibrate_td_from_rates(ti, gyro, cam, max_lag_ms=150)   # widened: found
    assert not ok.refused and ok.td_s == pytest.approx(-0.080, abs=0.5e-3)


def test_gate_refuses_periodic_motion():
    """A single 10 Hz tone repeats every 100 ms: peaks at -12 and +88 ms are equally good."""
    rng = np.random.default_rng(5)
    ti = np.arange(0, 20, 1 / IMU_HZ)
    w = lambda t: np.column_stack([np.sin(2 * np.pi * 10 * t), 0 * t, 0 * t])   # noqa: E731
    gyro = w(ti) + rng.normal(0, 0.01, (ti.size, 3))
    tc = np.arange(0, 20, 1 / 90.0)
    t0, t1 = tc[:-1], tc[1:]
    wc = np.column_stack([(np.cos(2 * np.pi * 10 * t0) - np.cos(2 * np.pi * 10 * t1)) / (2 * np.pi * 10 * (t1 - t0)),
                          0 * t0, 0 * t0]) + rng.normal(0, 0.02, (t0.size, 3))
    cam = CamRates(0.5 * (t0 + t1) + 0.012, t1 - t0, wc, np.full(t0.size, 50), np.ones(t0.size, int), t0.size)
    r = calibrate_td_from_rates(ti, gyro, cam, max_lag_ms=100, signal="best_axis")
    assert r.refused and "second peak" in r.reason, r.reason


# -------------------------------------------------------------- camera rotation rates
def _toy_camera():
    R_BC = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # z_cam = x_body
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [2.0, -3.0, 1.0], degrees=True).as_matrix() @ R_BC
    T[:3, 3] = [0.06, -0.02, 0.03]
    return CameraCalib(T_BS=T, resolution=(752, 480), intrinsics=np.array([458.6, 457.3, 367.2, 248.4]),
                       distortion=np.array([-0.283, 0.074, 1.9e-4, 1.8e-5]), rate_hz=CAM_HZ)


@pytest.mark.parametrize("trans_m, method", [(0.0, METHOD_ROTATION), (0.12, METHOD_ESSENTIAL)])
def test_fit_rotation_recovers_camera_rate(trans_m, method):
    cam = _toy_camera()
    model = CameraModel(cam)
    rng = np.random.default_rng(2)
    P = np.column_stack([rng.uniform(-3, 3, 250), rng.uniform(-2, 2, 250), rng.uniform(2, 8, 250)])
    w_c, dt = np.array([0.5, -1.2, 0.8]), 1 / CAM_HZ
    R_12 = Rotation.from_rotvec(w_c * dt).as_matrix()          # camera 2 in camera 1
    p_12 = np.array([trans_m, 0.5 * trans_m, 0.2 * trans_m])
    uv1 = model.project(P) + rng.normal(0, 0.2, (250, 2))
    uv2 = model.project((P - p_12) @ R_12) + rng.normal(0, 0.2, (250, 2))
    uv2[:20] += rng.uniform(-30, 30, (20, 2))                   # 8 % gross outliers
    R, n_in, meth = fit_rotation(model.undistort(uv1), model.undistort(uv2), model.focal)
    assert meth == method and n_in > 180
    np.testing.assert_allclose(rate_from_rotation(R, dt), w_c, atol=0.03)


def _synthetic_shake_sequence(late_s, duration=8.0, seed=0, amp=1.0):
    """Body rotating with the 3-tone shake in a room of landmarks; tracks from projection at
    the true capture instants, written with stamps late by late_s. IMU frame = body."""
    rng = np.random.default_rng(seed)
    cal = _toy_camera()
    model = CameraModel(cal)
    R_BC, p_BC = cal.T_BS[:3, :3], cal.T_BS[:3, 3]
    # angles whose body rate is (to first order) the 3 tones: roll 1.3 Hz, pitch 3.7, yaw 7.1
    A = amp * AMP / (2 * np.pi * FREQ)

    def R_WB(t):
        ang = A * np.sin(2 * np.pi * FREQ * t[:, None] + PHASE)
        return Rotation.from_euler("ZYX", ang[:, ::-1])          # Rz(yaw) Ry(pitch) Rx(roll)

    def omega_B(t, h=1e-4):
        return (R_WB(t - h / 2).inv() * R_WB(t + h / 2)).as_rotvec() / h

    d = rng.normal(size=(600, 3))
    L = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(2.0, 6.0, (600, 1))
    tc = np.arange(0.0, duration, 1 / CAM_HZ)
    ti = np.arange(-0.2, duration + 0.2, 1 / IMU_HZ)
    t_rows, id_rows, uv_rows = [], [], []
    Rb = R_WB(tc).as_matrix()
    for k, t in enumerate(tc):
        p_WB = 0.01 * np.array([np.sin(2 * np.pi * 1.1 * t), np.sin(2 * np.pi * 1.7 * t), 0.0])
        R_WC = Rb[k] @ R_BC
        p_WC = p_WB + Rb[k] @ p_BC
        Xc = (L - p_WC) @ R_WC
        front = Xc[:, 2] > 0.3
        uv = np.full((len(L), 2), -1.0)
        uv[front] = model.project(Xc[front])
        vis = front & model.in_image(uv, 4.0)
        idx = np.nonzero(vis)[0]
        t_rows.append(np.full(idx.size, int(round((t + late_s) * 1e9)), np.int64))
        id_rows.append(idx)
        uv_rows.append(uv[idx] + rng.normal(0, 0.3, (idx.size, 2)))
    tracks = Tracks(np.concatenate(t_rows), np.concatenate(id_rows).astype(np.int64), np.vstack(uv_rows))
    imu = ImuData((ti * 1e9).round().astype(np.int64), omega_B(ti) + rng.normal(0, 0.005, (ti.size, 3)),
                  np.zeros((ti.size, 3)))
    frames = CameraFrames(((tc + late_s) * 1e9).round().astype(np.int64), [None] * tc.size)
    return Sequence(root=None, imu=imu, frames=frames, cam=cal, imu_calib=ImuCalib(rate_hz=IMU_HZ),
                    tracks=tracks, name="synthetic-shake")


def test_camera_rates_match_gyro_in_body_frame():
    seq = _synthetic_shake_sequence(0.0, duration=3.0)
    cam = camera_rates(seq)
    assert len(cam) >= 0.95 * cam.n_pairs_tried
    t_imu = seq.imu.t_ns * 1e-9
    # the gyro's mean over each frame interval, in the body frame
    gi = np.column_stack([np.interp(cam.t_mid_s, t_imu, xcorr.moving_average(seq.imu.gyro[:, i], int(IMU_HZ / CAM_HZ)))
                          for i in range(3)])
    err = cam.omega_B - gi
    assert np.sqrt(np.mean(err ** 2)) < 0.03                    # rad/s (signal rms ~0.6)
    assert np.corrcoef(cam.omega_B[:, 2], gi[:, 2])[0, 1] > 0.99   # right axes and signs


def test_end_to_end_synthetic_tracks_camera_12ms_late():
    seq = _synthetic_shake_sequence(0.012)
    r = calibrate_td(seq)
    assert not r.refused, r.reason
    assert abs(r.td_s - (-0.012)) < 0.5e-3
    td, r2 = initial_td_from_calib(seq)
    assert td == pytest.approx(r.td_s) and r2.rho == pytest.approx(r.rho)


def _args(seq_path, **kw):
    a = dict(seq=str(seq_path), max_lag_ms=100.0, grid_hz=None, signal="auto", json=True, plot=None)
    a.update(kw)
    return SimpleNamespace(**a)


def test_cli_json_and_exit_status(capsys, tmp_path):
    from vio.calib.cli import run
    seq = _synthetic_shake_sequence(0.012, duration=6.0)
    assert run(seq, _args("x", plot=str(tmp_path / "xc.png"))) == 0
    out = json.loads(capsys.readouterr().out)               # exactly one JSON object
    assert {"td_s", "rho", "prominence", "refused", "reason"} <= set(out)
    assert out["refused"] is False and abs(out["td_s"] + 0.012) < 0.5e-3
    assert (tmp_path / "xc.png").stat().st_size > 0 and (tmp_path / "xc.json").exists()
    still = _synthetic_shake_sequence(0.012, duration=6.0, amp=0.0)
    assert run(still, _args("x")) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["refused"] is True and out["td_s"] is None and out["reason"]
    assert run(seq, _args("x", json=False)) == 0
    text = capsys.readouterr().out
    m = re.search(r"td = ([-+]\d+\.\d+)(?: ± \d+\.\d+)? ms \(camera stamps are (\d+\.\d+) ms late\)", text)
    assert m, text                                          # the sign convention AND in words
    assert abs(float(m.group(1)) + 12.0) < 0.5 and float(m.group(2)) == -float(m.group(1))


# ------------------------------------------------------------- simulated sequences
from vio.datasets.sim import core as sim  # noqa: E402  (a broken simulator must fail, not skip)


@pytest.mark.parametrize("td_ms, cam_hz, imu_hz", [(-12.0, 20.0, 200.0), (7.5, 30.0, 400.0)])
def test_simulated_shake_within_half_a_millisecond(td_ms, cam_hz, imu_hz):
    s = sim.simulate(route="shake", speed=2.0, duration=10.0, seed=4, effects=[f"time_offset:td_ms={td_ms}"],
                     camera_rate_hz=cam_hz, imu_rate_hz=imu_hz)
    td_true = s.truth["td_true_s"]
    assert td_true == pytest.approx(td_ms * 1e-3)
    td, r = initial_td_from_calib(s.seq)
    assert not r.refused, r.reason
    assert abs(td - td_true) < 0.5e-3
    assert r.td_sigma_s is not None and r.td_sigma_s < 1e-3


@pytest.mark.parametrize("route, kw", [("corridor", {}), ("shake", {"still_start_s": 10.0})])
def test_simulated_corridor_and_still_are_refused(route, kw):
    s = sim.simulate(route=route, speed=1.5, duration=10.0, seed=1, effects=["time_offset:td_ms=-12"], **kw)
    td, r = initial_td_from_calib(s.seq)
    assert td is None and r.refused and r.td_s is None
    assert "too little rotation" in r.reason


def test_cli_main_on_written_folders(tmp_path, capsys):
    from vio.cli import main as vio_main
    shake = sim.simulate(route="shake", duration=8.0, seed=2, effects=["time_offset:td_ms=-12"]).write(tmp_path / "shake")
    corr = sim.simulate(route="corridor", duration=8.0, seed=2, effects=["time_offset:td_ms=-12"]).write(tmp_path / "corr")
    assert vio_main(["calib-td", str(shake), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refused"] is False and abs(out["td_s"] + 0.012) < 0.5e-3
    assert vio_main(["calib-td", str(corr), "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out == {**out, "td_s": None, "refused": True} and "rotation" in out["reason"]
    assert vio_main(["calib-td", str(corr)]) == 2
    assert "REFUSED" in capsys.readouterr().out


@pytest.mark.slow
def test_simulated_shake_from_images_without_tracks(tmp_path):
    """No tracks.csv: the pairwise KLT of camrot measures the rotation from the PNGs."""
    from vio.datasets.io import load_sequence
    s = sim.simulate(route="shake", duration=6.0, seed=2, effects=["time_offset:td_ms=-12"],
                     images=True, still_start_s=0.0)
    seq = load_sequence(s.write(tmp_path / "img"))
    seq.tracks = None
    r = calibrate_td(seq)
    assert not r.refused, r.reason
    assert abs(r.td_s - s.truth["td_true_s"]) < 1.0e-3
