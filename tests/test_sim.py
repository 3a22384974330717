"""The simulator against its own definitions: exact IMU, exact projection, each effect
changes the written data exactly as documented (sign: t_imu = t_cam + td), route sanity,
track counts, write/load round trip, reproducibility."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.datasets.sim import parse_effect, simulate, truth_path
from vio.datasets.sim.camera import HEIGHT, Projector, default_calib
from vio.datasets.sim.routes import G_W, make_route
from vio.factors.camera import CameraModel

MS = 1_000_000  # ns per ms


def _R_from_q(q):
    return Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).as_matrix()


# ------------------------------------------------------------------ routes
@pytest.mark.parametrize("name", ["slalom", "figure8", "shake", "corridor", "drive_park_drive"])
def test_route_derivatives_are_analytic(name):
    """v, a and omega_b are the exact derivatives of p and R (central differences agree)."""
    r = make_route(name, 2.5, 40.0, 1.0)
    t = np.linspace(0.5, 39.5, 3001)
    h = 1e-5
    s0, sp, sm = r(t), r(t + h), r(t - h)
    assert np.allclose((sp.p - sm.p) / (2 * h), s0.v, atol=1e-5)
    assert np.allclose((sp.v - sm.v) / (2 * h), s0.a, atol=1e-4)
    W = np.einsum("nji,njk->nik", s0.R, (sp.R - sm.R) / (2 * h))
    w_num = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    assert np.allclose(w_num, s0.omega_b, atol=1e-5)


def test_still_start_and_ramp():
    r = make_route("slalom", 2.0, 20.0, 1.0)
    st = r(np.linspace(0.0, 1.0, 101))
    assert np.all(st.v == 0) and np.all(st.a == 0) and np.all(st.omega_b == 0)
    assert np.ptp(st.p, axis=0).max() == 0
    moving = r(np.array([5.0, 10.0]))
    assert np.all(np.linalg.norm(moving.v, axis=1) > 1.5)
    r0 = make_route("slalom", 2.0, 20.0, 0.0)        # no still start: at speed from t = 0
    assert np.linalg.norm(r0(np.array([0.0])).v) > 1.5


def test_corridor_has_no_rotation():
    res = simulate("corridor", duration=8.0, imu_noise=False)
    assert np.all(res.seq.imu.gyro == 0.0)
    R = _R_from_q(res.seq.gt.q)
    assert np.allclose(R, np.eye(3), atol=1e-12)
    v = res.seq.gt.v
    assert np.allclose(v[-50:, 0], 2.0) and np.all(v[:, 1:] == 0)


def test_drive_park_drive_parks_still_for_at_least_5_s():
    for duration in (40.0, 20.0):
        res = simulate("drive_park_drive", duration=duration, imu_noise=False)
        iv = res.truth["still_intervals_ns"][-1]
        assert (iv[1] - iv[0]) >= 5e9
        gt = res.seq.gt
        m = (gt.t_ns >= iv[0]) & (gt.t_ns <= iv[1])
        assert m.sum() >= 5 * 200
        assert np.all(gt.v[m] == 0.0)
        assert np.ptp(gt.p[m], axis=0).max() < 1e-9
        assert np.all(res.seq.imu.gyro[m] == 0.0)
        assert np.allclose(res.seq.imu.accel[m], _R_from_q(gt.q[m]).transpose(0, 2, 1) @ -G_W, atol=1e-9)
        # it really drives before and after
        assert np.linalg.norm(gt.v[gt.t_ns < iv[0]], axis=1).max() > 1.5
        assert np.linalg.norm(gt.v[gt.t_ns > iv[1]], axis=1).max() > 1.5
    assert res.truth["still_intervals_ns"][-1][1] - res.truth["still_intervals_ns"][-1][0] < 20e9
    with pytest.raises(VioError):
        simulate("drive_park_drive", duration=10.0)


def test_shake_rotates_at_1_to_10_hz_and_a_few_rad_s():
    res = simulate("shake", duration=12.0, imu_noise=False)
    w = res.seq.imu.gyro[400:]          # after still start and ramp
    assert 1.5 < np.abs(w).max() < 8.0
    spec = np.abs(np.fft.rfft(w - w.mean(0), axis=0)) ** 2
    f = np.fft.rfftfreq(w.shape[0], 1 / 200.0)
    band = (f >= 1.0) & (f <= 10.0)
    assert spec[band].sum() / spec.sum() > 0.95
    p = res.seq.gt.p
    assert np.ptp(p, axis=0).max() < 0.2   # small translation


def test_figure8_rotates_about_all_axes():
    res = simulate("figure8", duration=20.0, imu_noise=False)
    w = np.abs(res.seq.imu.gyro).max(axis=0)
    assert np.all(w > 0.3)
    assert np.ptp(res.seq.gt.p[:, 2]) > 0.5


# ------------------------------------------------------------------ IMU
def _rk4_integrate(t_ns, gyro, accel, p0, v0, R0):
    """Integrate the written IMU samples over steps of 2 dt (samples k, k+1, k+2 = start, mid,
    end): orientation by a third-order Magnus expansion of the quadratic gyro interpolant, then
    RK4 for velocity and position (k2 = k3 since the forces depend on time only: Simpson)."""
    p, v, R = p0.copy(), v0.copy(), R0.copy()
    out_p = [p.copy()]
    dt = (t_ns[2] - t_ns[0]) * 1e-9
    for k in range(0, len(t_ns) - 2, 2):
        w0, w1, w2 = gyro[k], gyro[k + 1], gyro[k + 2]
        R_mid = R @ Rotation.from_rotvec(dt / 2 * (5 * w0 + 8 * w1 - w2) / 12).as_matrix()
        R_end = R @ Rotation.from_rotvec(dt * (w0 + 4 * w1 + w2) / 6
                                         + dt * dt / 12 * np.cross(w0, w2)).as_matrix()
        f0, f1, f2 = R @ accel[k] + G_W, R_mid @ accel[k + 1] + G_W, R_end @ accel[k + 2] + G_W
        p = p + dt * v + dt * dt / 6 * (f0 + 2 * f1)
        v = v + dt / 6 * (f0 + 4 * f1 + f2)
        R = R_end
        out_p.append(p.copy())
    return np.array(out_p), v, R


@pytest.mark.parametrize("name", ["slalom", "figure8", "shake"])
def test_noise_free_imu_integrates_to_ground_truth(name):
    res = simulate(name, duration=9.0, imu_noise=False, speed=3.0)
    imu, gt = res.seq.imu, res.seq.gt
    assert np.array_equal(imu.t_ns, gt.t_ns)
    k0 = 600                                  # 3 s in: moving at speed
    k1 = k0 + 1000                            # 5 s of integration
    R0 = _R_from_q(gt.q[k0:k0 + 1])[0]
    P, v, R = _rk4_integrate(imu.t_ns[k0:k1 + 1], imu.gyro[k0:k1 + 1], imu.accel[k0:k1 + 1],
                             gt.p[k0], gt.v[k0], R0)
    err = np.linalg.norm(P - gt.p[k0:k1 + 1:2], axis=1).max()
    assert err < 0.01, err
    assert np.linalg.norm(v - gt.v[k1]) < 0.01


def test_imu_noise_statistics_match_sensor_yaml():
    res = simulate("corridor", duration=30.0, imu_noise=True)
    imu, gt, cal = res.seq.imu, res.seq.gt, res.seq.imu_calib
    ref = simulate("corridor", duration=30.0, imu_noise=False).seq.imu
    n_g = imu.gyro - ref.gyro - gt.bg
    n_a = imu.accel - ref.accel - gt.ba
    rate = cal.rate_hz
    assert np.std(n_g) == pytest.approx(cal.gyroscope_noise_density * np.sqrt(rate), rel=0.05)
    assert np.std(n_a) == pytest.approx(cal.accelerometer_noise_density * np.sqrt(rate), rel=0.05)
    dbg = np.diff(gt.bg, axis=0)
    assert np.std(dbg) == pytest.approx(cal.gyroscope_random_walk * np.sqrt(1 / rate), rel=0.05)
    dba = np.diff(gt.ba, axis=0)
    assert np.std(dba) == pytest.approx(cal.accelerometer_random_walk * np.sqrt(1 / rate), rel=0.05)


# ------------------------------------------------------------------ camera
@pytest.mark.parametrize("name", ["slalom", "figure8", "shake"])
def test_projection_at_ground_truth_reproduces_noise_free_tracks(name):
    res = simulate(name, duration=6.0, pixel_noise_px=0.0, imu_noise=False,
                   effects=["extrinsics:rot_deg=2,trans_cm=3", "time_offset:td_ms=7"])
    seq, truth = res.seq, res.truth
    T = np.array(truth["T_BS_cam_true"])
    cam = CameraModel(seq.cam)
    L = np.array(truth["landmarks"])
    lm_of_track = np.array(truth["track_landmark"])
    gt_index = {int(t): i for i, t in enumerate(seq.gt.t_ns)}
    t_written = np.array(truth["frames"]["t_written_ns"])
    t_true = np.array(truth["frames"]["t_true_ns"])
    true_of_written = dict(zip(t_written.tolist(), t_true.tolist()))
    tr = seq.tracks
    worst = 0.0
    for stamp in np.unique(tr.t_ns):
        m = tr.t_ns == stamp
        g = gt_index[true_of_written[int(stamp)]]        # frames fall on IMU/GT samples
        R_wb = _R_from_q(seq.gt.q[g:g + 1])[0]
        X = L[lm_of_track[tr.track_id[m]]]
        p_b = (X - seq.gt.p[g]) @ R_wb
        p_c = (p_b - T[:3, 3]) @ T[:3, :3]
        uv = cam.project(p_c)
        worst = max(worst, np.abs(uv - tr.uv[m]).max())
    assert worst < 1e-6, worst


def test_tracks_per_frame_and_track_ids():
    for name, dur in (("slalom", 10.0), ("figure8", 10.0), ("shake", 8.0), ("corridor", 8.0),
                      ("drive_park_drive", 20.0)):
        res = simulate(name, duration=dur)
        tr = res.seq.tracks
        _, counts = np.unique(tr.t_ns, return_counts=True)
        assert len(counts) == len(res.seq.frames)
        assert 100 <= counts.mean() <= 200, (name, counts.mean())
        assert counts.min() >= 50, (name, counts.min())
        # one observation per track per frame; a track spans consecutive frames only
        pairs = np.stack([tr.t_ns, tr.track_id], 1)
        assert len(np.unique(pairs, axis=0)) == len(tr)
        frame_no = {int(t): i for i, t in enumerate(res.seq.frames.t_ns)}
        fidx = np.array([frame_no[int(t)] for t in tr.t_ns])
        for tid in np.unique(tr.track_id)[::7]:
            f = np.sort(fidx[tr.track_id == tid])
            assert np.all(np.diff(f) == 1)
        # a landmark that comes back gets a new track id
        lm = np.array(res.truth["track_landmark"])
        assert len(lm) == res.truth["n_tracks"] == tr.track_id.max() + 1
        # observations inside the image
        assert np.all((tr.uv >= 0) & (tr.uv <= [751, 479]))


def test_pixel_noise_sigma():
    a = simulate("slalom", duration=5.0, pixel_noise_px=0.0)
    b = simulate("slalom", duration=5.0, pixel_noise_px=0.7)
    d = b.seq.tracks.uv - a.seq.tracks.uv
    assert np.array_equal(a.seq.tracks.track_id, b.seq.tracks.track_id)
    assert np.std(d) == pytest.approx(0.7, rel=0.05)


# ------------------------------------------------------------------ effects on written stamps
def _frames(res):
    f = res.truth["frames"]
    return (np.array(f["t_true_ns"]), np.array(f["t_written_ns"]), np.array(f["exposure_ns"]))


def test_no_effect_writes_true_instants():
    res = simulate("slalom", duration=5.0)
    t_true, t_w, _ = _frames(res)
    assert np.array_equal(res.seq.frames.t_ns, t_true)
    assert np.array_equal(t_true, t_w)
    assert np.all(np.diff(t_true) == 50 * MS)
    assert res.truth["td_true_s"] == 0.0
    assert np.array_equal(res.seq.imu.t_ns, res.seq.gt.t_ns)
    assert np.array_equal(res.seq.frames.counter, np.arange(len(t_true)))


def test_time_offset_sign():
    """td = -12 ms (camera stamps 12 ms late): written = true + 12 ms; t_imu = t_cam + td."""
    base = simulate("slalom", duration=5.0)
    res = simulate("slalom", duration=5.0, effects=["time_offset:td_ms=-12"])
    t_true, t_w, _ = _frames(res)
    assert np.array_equal(res.seq.frames.t_ns, t_true + 12 * MS)
    assert np.array_equal(t_true, base.seq.frames.t_ns)
    assert res.truth["td_true_s"] == pytest.approx(-0.012, abs=1e-12)
    assert np.allclose(np.array(res.truth["td_true_per_frame_s"]), -0.012, atol=1e-12)
    # t_imu = t_cam + td gives the true instant back
    assert np.array_equal(res.seq.frames.t_ns + int(round(res.truth["td_true_s"] * 1e9)), t_true)
    # nothing else changes
    assert np.array_equal(res.seq.tracks.uv, base.seq.tracks.uv)
    assert np.array_equal(res.seq.tracks.t_ns, base.seq.tracks.t_ns + 12 * MS)
    assert np.array_equal(res.seq.imu.t_ns, base.seq.imu.t_ns)


def test_exposure_latency():
    res = simulate("slalom", duration=8.0, effects=["exposure:latency_ms=2"])
    t_true, _, e = _frames(res)
    assert np.array_equal(res.seq.frames.exposure_ns, e)
    assert np.array_equal(res.seq.frames.t_ns, t_true - e // 2 + 2 * MS)
    assert e.min() <= 1.5 * MS and e.max() >= 18 * MS     # auto-exposure swings 1 -> 20 ms
    td = np.array(res.truth["td_true_per_frame_s"])
    k, td0 = np.polyfit(e * 1e-9, td, 1)
    assert k == pytest.approx(0.5, abs=1e-6) and td0 == pytest.approx(-0.002, abs=1e-9)
    assert res.truth["td_true_s"] is None
    fixed = simulate("slalom", duration=5.0, exposure="fixed", exposure_ms=8.0,
                     effects=["exposure:latency_ms=1"])
    t_true, _, e = _frames(fixed)
    assert np.all(e == 8 * MS)
    assert fixed.truth["td_true_s"] == pytest.approx(0.004 - 0.001, abs=1e-12)


def test_clock_drift():
    res = simulate("slalom", duration=10.0, effects=["clock_drift:ppm=100,td_ms=-3"])
    t_true, _, _ = _frames(res)
    expect = t_true + 3 * MS + np.rint(100e-6 * (t_true - t_true[0])).astype(np.int64)
    assert np.array_equal(res.seq.frames.t_ns, expect)
    td = np.array(res.truth["td_true_per_frame_s"])
    slope = np.polyfit((t_true - t_true[0]) * 1e-9, td, 1)[0]
    assert slope == pytest.approx(-100e-6, rel=1e-4)
    assert res.truth["td_model"]["drift_s_per_s"] == pytest.approx(-100e-6)


def test_combined_clock_effects_follow_td_model():
    res = simulate("figure8", duration=8.0, camera_phase_ms=2.345,
                   effects=["clock_drift:ppm=-40", "exposure:latency_ms=3", "time_offset:td_ms=4"])
    t_true, _, e = _frames(res)
    assert np.all((t_true - res.truth["t0_ns"]) % 5_000_000 == 2_345_000)   # off the IMU grid
    m = res.truth["td_model"]
    pred = m["td0_s"] + m["k_exposure"] * e * 1e-9 + m["drift_s_per_s"] * (t_true - m["t_ref_ns"]) * 1e-9
    assert np.abs(pred - np.array(res.truth["td_true_per_frame_s"])).max() < 1.5e-9
    assert m["td0_s"] == pytest.approx(0.004 - 0.003)
    expect = (t_true - 4 * MS - e // 2 + 3 * MS
              + np.rint(-40e-6 * (t_true - t_true[0])).astype(np.int64))
    assert np.array_equal(res.seq.frames.t_ns, expect)


def test_imu_batch():
    base = simulate("slalom", duration=5.0)
    res = simulate("slalom", duration=5.0, effects=["imu_batch:size=32,latency_ms=1.5"])
    t_true = base.seq.imu.t_ns
    t_w = res.seq.imu.t_ns
    n = len(t_true)
    for j in range(0, n, 32):
        burst = slice(j, min(j + 32, n))
        assert np.all(t_w[burst] == t_true[min(j + 31, n - 1)] + 1_500_000)
    assert np.all(np.diff(t_w) >= 0) and np.sum(np.diff(t_w) == 0) == n - int(np.ceil(n / 32))
    assert np.array_equal(res.seq.gt.t_ns, t_true)            # truth keeps the true stamps
    assert np.array_equal(res.seq.imu.gyro, base.seq.imu.gyro)
    assert np.array_equal(res.seq.frames.t_ns, base.seq.frames.t_ns)


def test_frame_drops_local_counter():
    res = simulate("slalom", duration=10.0, effects=["frame_drops:rate=0.1"])
    f = res.truth["frames"]
    counter = np.array(f["counter"])
    t_true = np.array(f["t_true_ns"])
    assert counter[0] == 0 and len(res.truth["frames_dropped"]) > 5
    assert np.array_equal(res.seq.frames.counter, counter)
    assert np.array_equal(t_true, t_true[0] + counter * 50 * MS)
    n_local = np.arange(len(counter))
    assert np.array_equal(res.seq.frames.t_ns, t_true[0] + n_local * 50 * MS)
    # after k drops the stamps are k periods early: td_i = k * period
    td = np.array(res.truth["td_true_per_frame_s"])
    assert np.allclose(td, (counter - n_local) * 0.05, atol=1e-12)
    # exposure and tracks follow the written stamps
    assert len(res.seq.frames.exposure_ns) == len(counter)
    assert set(np.unique(res.seq.tracks.t_ns)) == set(res.seq.frames.t_ns.tolist())
    # drops combine with a time offset additively
    both = simulate("slalom", duration=10.0, effects=["frame_drops:rate=0.1", "time_offset:td_ms=5"])
    assert np.array_equal(both.seq.frames.t_ns, res.seq.frames.t_ns - 5 * MS)


def test_rolling_shutter_moves_pixels_not_stamps():
    kw = dict(route="shake", duration=5.0, pixel_noise_px=0.0, imu_noise=False)
    base = simulate(**kw)
    line = 30e-6
    res = simulate(**kw, effects=[f"rolling_shutter:line_us={line * 1e6:g}"])
    assert np.array_equal(res.seq.frames.t_ns, base.seq.frames.t_ns)
    assert res.truth["line_time_s"] == pytest.approx(line)
    # each observation is the projection at its own row's instant
    rt = res.route
    proj = Projector(default_calib())
    tr = res.seq.tracks
    X = res.landmarks[res.extras["landmark"]]
    t_mid = (tr.t_ns - res.truth["t0_ns"]).astype(float) * 1e-9
    t_row = t_mid + (tr.uv[:, 1] - HEIGHT / 2) * line
    st = rt(t_row)
    uv = proj.model.project(proj.to_cam(X, st.p, st.R))
    assert np.abs(uv - tr.uv).max() < 1e-6
    # it really moved them: same landmarks differ from the global-shutter projection
    b = {(int(t), int(lm)): uv0 for t, lm, uv0 in zip(base.seq.tracks.t_ns, base.extras["landmark"],
                                                      base.seq.tracks.uv)}
    diffs = [np.abs(u - b[(int(t), int(lm))]).max() for t, lm, u in
             zip(tr.t_ns, res.extras["landmark"], tr.uv) if (int(t), int(lm)) in b]
    assert np.max(diffs) > 0.5


def test_extrinsics_changes_only_written_T_BS():
    base = simulate("slalom", duration=5.0)
    res = simulate("slalom", duration=5.0, effects=["extrinsics:rot_deg=1.5,trans_cm=4"])
    T_true = np.array(res.truth["T_BS_cam_true"])
    T_w = res.seq.cam.T_BS
    assert np.allclose(T_true, base.seq.cam.T_BS)
    ang = np.rad2deg(Rotation.from_matrix(T_w[:3, :3] @ T_true[:3, :3].T).magnitude())
    assert ang == pytest.approx(1.5, abs=1e-9)
    assert np.linalg.norm(T_w[:3, 3] - T_true[:3, 3]) == pytest.approx(0.04, abs=1e-12)
    assert np.array_equal(res.seq.tracks.uv, base.seq.tracks.uv)
    assert np.array_equal(res.seq.frames.t_ns, base.seq.frames.t_ns)
    assert res.truth["td_true_s"] == 0.0


def test_parse_effect():
    assert parse_effect("time_offset:td_ms=-12") == ("time_offset", {"td_ms": -12.0})
    assert parse_effect("imu_batch") == ("imu_batch", {"size": 32, "latency_ms": 0.0})
    assert parse_effect("clock_drift:ppm=20")[1] == {"ppm": 20.0, "td_ms": 0.0}
    for bad in ("nope", "time_offset", "time_offset:td=3", "time_offset:td_ms=x",
                "imu_batch:size=2.5", "frame_drops:rate=1.5"):
        with pytest.raises(VioError):
            parse_effect(bad)
    with pytest.raises(VioError):
        simulate("slalom", duration=5.0, effects=["time_offset:td_ms=1", "time_offset:td_ms=2"])


# ------------------------------------------------------------------ files and reproducibility
def test_write_load_round_trip(tmp_path):
    from vio.datasets.io import load_sequence

    res = simulate("figure8", duration=5.0, effects=["time_offset:td_ms=-12", "frame_drops:rate=0.1",
                                                    "extrinsics"])
    out = tmp_path / "SEQ"
    res.write(out)
    assert truth_path(out) == tmp_path / "SEQ.truth.json" and truth_path(out).is_file()
    assert not (out / "SEQ.truth.json").exists()
    truth = json.loads(truth_path(out).read_text())
    # frame drops: the driver stamps frames from its own count, so td is not one number
    # (None): each frame after a drop is stamped earlier by the periods lost (td grows)
    # expected from what was injected: -12 ms, plus one 50 ms period for every frame lost
    # before this one (the written frame counter is the true frame index)
    per_frame = np.array(truth["td_true_per_frame_s"])
    assert truth["td_true_s"] is None
    counter = load_sequence(out).frames.counter
    lost = counter - np.arange(len(counter))
    assert lost[0] == 0 and lost[-1] >= 5, "frame_drops:rate=0.1 drops frames on 5 s"
    np.testing.assert_allclose(per_frame, -0.012 + 0.050 * lost, rtol=0, atol=1e-9)
    assert simulate("figure8", duration=5.0, effects=["time_offset:td_ms=-12", "extrinsics"]
                    ).truth["td_true_s"] == pytest.approx(-0.012)
    assert truth["effects"][0]["name"] == "frame_drops"
    seq = load_sequence(out)
    a = res.seq
    assert np.array_equal(seq.imu.t_ns, a.imu.t_ns)
    assert np.array_equal(seq.imu.gyro, a.imu.gyro) and np.array_equal(seq.imu.accel, a.imu.accel)
    assert np.array_equal(seq.frames.t_ns, a.frames.t_ns)
    assert np.array_equal(seq.frames.exposure_ns, a.frames.exposure_ns)
    assert np.array_equal(seq.frames.counter, a.frames.counter)
    assert np.array_equal(seq.tracks.track_id, a.tracks.track_id)
    assert np.array_equal(seq.tracks.uv, a.tracks.uv)
    assert np.allclose(seq.cam.T_BS, a.cam.T_BS, atol=1e-15)
    assert np.allclose(seq.cam.intrinsics, a.cam.intrinsics)
    assert seq.imu_calib.gyroscope_noise_density == a.imu_calib.gyroscope_noise_density
    assert np.array_equal(seq.gt.p, a.gt.p) and np.array_equal(seq.gt.ba, a.gt.ba)


def test_reproducible_with_seed():
    a = simulate("slalom", duration=4.0, seed=3, effects=["frame_drops"])
    b = simulate("slalom", duration=4.0, seed=3, effects=["frame_drops"])
    c = simulate("slalom", duration=4.0, seed=4, effects=["frame_drops"])
    assert np.array_equal(a.seq.imu.gyro, b.seq.imu.gyro)
    assert np.array_equal(a.seq.tracks.uv, b.seq.tracks.uv)
    assert np.array_equal(a.landmarks, b.landmarks)
    assert a.truth == b.truth
    assert not np.array_equal(a.landmarks, c.landmarks)
    assert not np.array_equal(a.seq.imu.gyro, c.seq.imu.gyro)


def test_cli_writes_sequence_and_truth(tmp_path, capsys):
    import argparse

    from vio.datasets.sim import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    out = tmp_path / "S"
    args = p.parse_args(["--route", "corridor", "--duration", "3", "--effect", "time_offset:td_ms=-12",
                         "--out", str(out)])
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "camera stamps are 12.00 ms late" in text
    assert (out / "mav0" / "cam0" / "tracks.csv").is_file() and truth_path(out).is_file()
    with pytest.raises(VioError):
        cli.main(args)                       # refuses to overwrite without --force


def test_imu_batch_sequence_loads_with_equal_stamps_kept(tmp_path):
    from vio.datasets.io import load_sequence

    res = simulate("corridor", duration=3.0, effects=["imu_batch:size=32"])
    res.write(tmp_path / "B")
    seq = load_sequence(tmp_path / "B", repair=True)
    assert np.array_equal(seq.imu.t_ns, res.seq.imu.t_ns)       # bursts written as they are
    assert np.array_equal(seq.gt.t_ns, res.seq.gt.t_ns)
