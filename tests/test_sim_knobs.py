"""The simulator's realism knobs against known truth: rotor vibration (RMS, aliased spectrum,
zero mean, present while still), initial IMU biases, the track budget, outlier observations,
the v101like preset, and that every knob off leaves the default output unchanged."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.datasets.sim import simulate, truth_path
from vio.datasets.sim.camera import Projector, default_calib, project_frame
from vio.datasets.sim.routes import G_W


def _R_from_q(q):
    return Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).as_matrix()


def _still(res):
    """Mask of the IMU samples inside the still start."""
    a, b = res.truth["still_intervals_ns"][0]
    t = res.seq.imu.t_ns
    return (t >= a) & (t <= b)


# ------------------------------------------------------------------ vibration
@pytest.fixture(scope="module")
def vib_pair():
    kw = dict(route="slalom", duration=10.0, seed=5)
    return simulate(**kw), simulate(**kw, vibration=0.3)


def test_vibration_rms_and_default_gyro_ratio(vib_pair):
    clean, vib = vib_pair
    da = vib.seq.imu.accel - clean.seq.imu.accel
    dg = vib.seq.imu.gyro - clean.seq.imu.gyro
    assert np.sqrt(np.mean(da ** 2, axis=0)) == pytest.approx([0.3] * 3, rel=0.10)
    assert np.sqrt(np.mean(dg ** 2, axis=0)) == pytest.approx([0.05] * 3, rel=0.10)   # 0.05 per 0.3
    moving = vib.seq.imu.t_ns > vib.truth["t0_ns"] + 3e9          # also where it moves
    assert np.sqrt(np.mean(da[moving] ** 2)) == pytest.approx(0.3, rel=0.10)
    # everything else is the same sequence (own random stream): gt, tracks, stamps
    assert np.array_equal(vib.seq.gt.p, clean.seq.gt.p) and np.array_equal(vib.seq.gt.bg, clean.seq.gt.bg)
    assert np.array_equal(vib.seq.tracks.uv, clean.seq.tracks.uv)
    assert np.array_equal(vib.seq.imu.t_ns, clean.seq.imu.t_ns)
    v = vib.truth["vibration"]
    assert v["accel_rms_m_s2"] == 0.3 and v["gyro_rms_rad_s"] == pytest.approx(0.05)
    assert v["camera_pose_perturbed"] is False and v["displacement_rms_m"] < 1e-6
    assert clean.truth["vibration"] is None


def test_vibration_present_and_zero_mean_while_still(vib_pair):
    clean, vib = vib_pair
    m = _still(vib)
    assert m.sum() >= 190
    assert np.all(vib.seq.gt.v[m] == 0.0)                       # the body is still ...
    da = (vib.seq.imu.accel - clean.seq.imu.accel)[m]
    assert 0.15 < np.std(np.linalg.norm(vib.seq.imu.accel[m], axis=1)) < 0.5   # ... rotors run
    assert np.abs(da.mean(0)).max() < 0.01                       # zero mean (vs 0.3 RMS)
    # the still-start mean accel is still gravity (plus the bias) within noise
    R = _R_from_q(vib.seq.gt.q[m])
    f_true = np.einsum("nji,j->ni", R, -G_W) + vib.seq.gt.ba[m]
    assert np.abs(vib.seq.imu.accel[m].mean(0) - f_true.mean(0)).max() < 0.01
    assert np.abs(vib.seq.imu.gyro[m].mean(0) - vib.seq.gt.bg[m].mean(0)).max() < 1e-3


def _peak_hz(x, rate):
    S = (np.abs(np.fft.rfft(x - x.mean(0), axis=0)) ** 2).sum(1)
    f = np.fft.rfftfreq(x.shape[0], 1.0 / rate)
    return f, S, f[np.argmax(S)]


@pytest.mark.parametrize("imu_rate,alias", [(200.0, 80.0), (400.0, 120.0)])
def test_vibration_spectrum_is_narrow_band_at_the_aliased_frequency(imu_rate, alias):
    kw = dict(route="corridor", duration=8.0, imu_noise=False, imu_rate_hz=imu_rate)
    clean, vib = simulate(**kw), simulate(**kw, vibration=0.3, vibration_gyro=0.06)
    assert vib.truth["vibration"]["aliased_hz"] == alias
    for d in (vib.seq.imu.accel - clean.seq.imu.accel, vib.seq.imu.gyro - clean.seq.imu.gyro):
        f, S, pk = _peak_hz(d, imu_rate)
        assert abs(pk - alias) < 0.03 * 120 + 0.5
        band = np.abs(f - alias) <= 0.03 * 120 + 1.0
        assert S[band].sum() / S.sum() > 0.98                      # narrow band ...
        assert S[np.abs(f - pk) <= 0.5].sum() / S.sum() < 0.7      # ... but not a pure tone
    assert np.sqrt(np.mean((vib.seq.imu.gyro - clean.seq.imu.gyro) ** 2)) == pytest.approx(0.06, rel=0.1)
    # the amplitude wanders: RMS over 0.5 s windows varies
    d = (vib.seq.imu.accel - clean.seq.imu.accel)[: int(7 * imu_rate)]
    w = np.sqrt(np.mean(d.reshape(-1, int(imu_rate / 2), 3) ** 2, axis=1))
    assert np.all(w.std(0) / w.mean(0) > 0.05)


def test_vibration_frequency_option():
    res = simulate("corridor", duration=6.0, imu_noise=False, vibration=0.2, vibration_hz=150.0)
    ref = simulate("corridor", duration=6.0, imu_noise=False)
    _, _, pk = _peak_hz(res.seq.imu.accel - ref.seq.imu.accel, 200.0)
    assert abs(pk - 50.0) < 0.03 * 150 + 0.5 and res.truth["vibration"]["aliased_hz"] == 50.0
    with pytest.raises(VioError):
        simulate("corridor", duration=3.0, vibration=-1.0)


# ------------------------------------------------------------------ biases
def test_gyro_and_accel_bias_magnitudes_match_the_still_start():
    base = simulate("slalom", duration=6.0, seed=2)
    res = simulate("slalom", duration=6.0, seed=2, gyro_bias=0.08, accel_bias=0.2, vibration=0.3)
    bg = np.array(res.truth["gyro_bias_init_rad_s"])
    ba = np.array(res.truth["accel_bias_init_m_s2"])
    assert np.linalg.norm(bg) == pytest.approx(0.08, abs=1e-12)
    assert np.linalg.norm(ba) == pytest.approx(0.2, abs=1e-12)
    assert np.allclose(res.seq.gt.bg[0], bg) and np.allclose(res.seq.gt.ba[0], ba)
    # random direction from the seed: the direction of the default draw
    d0 = np.array(base.truth["gyro_bias_init_rad_s"])
    assert np.allclose(bg / 0.08, d0 / np.linalg.norm(d0))
    m = _still(res)
    assert np.abs(res.seq.imu.gyro[m].mean(0) - bg).max() < 1e-3          # true rate is 0
    f_true = np.einsum("nji,j->ni", _R_from_q(res.seq.gt.q[m]), -G_W)
    assert np.abs((res.seq.imu.accel[m] - f_true).mean(0) - ba).max() < 0.01
    assert res.truth["gyro_bias_request"] == 0.08 and base.truth["gyro_bias_request"] is None
    other = simulate("slalom", duration=6.0, seed=3, gyro_bias=0.08)
    assert not np.allclose(other.truth["gyro_bias_init_rad_s"], bg)     # seed moves the direction


def test_bias_components_and_without_imu_noise():
    res = simulate("corridor", duration=4.0, imu_noise=False, gyro_bias="0.01,-0.02,0.03",
                   accel_bias=[0.1, 0.0, -0.2])
    ref = simulate("corridor", duration=4.0, imu_noise=False)
    assert np.allclose(res.seq.imu.gyro - ref.seq.imu.gyro, [0.01, -0.02, 0.03], atol=1e-15)
    assert np.allclose(res.seq.imu.accel - ref.seq.imu.accel, [0.1, 0.0, -0.2], atol=1e-12)
    assert res.truth["accel_bias_request"] == [0.1, 0.0, -0.2]
    assert np.allclose(res.seq.gt.ba, [0.1, 0.0, -0.2])
    for bad in ("1,2", "x", -0.1):
        with pytest.raises(VioError):
            simulate("corridor", duration=3.0, gyro_bias=bad)


# ------------------------------------------------------------------ tracks
@pytest.mark.parametrize("route,dur", [("slalom", 12.0), ("figure8", 12.0)])
def test_twenty_tracks_per_frame_stay_long_lived(route, dur):
    res = simulate(route, duration=dur, max_tracks=20)
    tr = res.seq.tracks
    _, counts = np.unique(tr.t_ns, return_counts=True)
    assert counts.max() <= 20 and counts.mean() >= 19.5
    frame_no = {int(t): i for i, t in enumerate(res.seq.frames.t_ns)}
    fidx = np.array([frame_no[int(t)] for t in tr.t_ns])
    lengths = []
    for tid in np.unique(tr.track_id):
        f = np.sort(fidx[tr.track_id == tid])
        assert np.all(np.diff(f) == 1)                       # consecutive frames only
        lengths.append(len(f))
    assert np.median(lengths) >= 20                          # a second or more per track
    assert res.truth["track_length_median_frames"] == np.median(lengths)
    assert res.truth["max_tracks"] == 20


# ------------------------------------------------------------------ outliers
def test_displaced_outliers_fraction_and_magnitudes():
    kw = dict(route="slalom", duration=10.0, pixel_noise_px=0.0, seed=1)
    clean = simulate(**kw)
    res = simulate(**kw, outliers=0.05, outlier_switch=0.0)
    tr, kind = res.seq.tracks, res.extras["outlier_kind"]
    assert np.array_equal(tr.track_id, clean.seq.tracks.track_id)      # same ids, same rows
    assert np.array_equal(tr.t_ns, clean.seq.tracks.t_ns)
    inl = kind == 0
    assert np.array_equal(tr.uv[inl], clean.seq.tracks.uv[inl])
    n, p = len(tr), 0.05
    frac = np.mean(kind != 0)
    assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / n)              # binomial
    assert set(np.unique(kind)) == {0, 1}
    d = np.linalg.norm(tr.uv[~inl] - res.extras["uv_true"][~inl], axis=1)
    assert d.min() >= 5.0 - 1e-9 and d.max() <= 50.0 + 1e-9
    assert d.mean() == pytest.approx(27.5, abs=2.0)                   # uniform 5-50 px
    assert np.all((tr.uv >= 0) & (tr.uv <= [751, 479]))
    o = res.truth["outliers"]
    assert o["n_outliers"] == int((~inl).sum()) and o["n_observations"] == n
    assert o["fraction"] == pytest.approx(frac)
    stamps = np.array(res.truth["frames"]["t_written_ns"])
    rows = {(int(stamps[f]), t) for f, t, _ in o["observations"]}
    assert rows == {(int(a), int(b)) for a, b in zip(tr.t_ns[~inl], tr.track_id[~inl])}


def test_id_switch_outliers_observe_another_landmark_for_a_while():
    kw = dict(route="slalom", duration=10.0, pixel_noise_px=0.0, seed=2)
    res = simulate(**kw, outliers=0.08, outlier_switch=1.0)
    tr, kind = res.seq.tracks, res.extras["outlier_kind"]
    o = res.truth["outliers"]
    sw = kind == 2
    assert o["n_switched"] == sw.sum() > 0 and o["n_switch_runs"] > 10
    assert abs(sw.mean() - 0.08) < 0.3 * 0.08                           # clustered, truncated runs
    rt, proj, L = res.route, Projector(default_calib()), res.landmarks
    frame_no = {int(t): i for i, t in enumerate(res.seq.frames.t_ns)}
    t_true = res.extras["t_true_ns"]
    own = res.extras["landmark"]
    matched = np.full(len(tr), -1)
    fidx = np.array([frame_no[int(t)] for t in tr.t_ns])
    for j in np.unique(fidx[sw]):
        uv, ok, _, _ = project_frame(proj, rt, L, (t_true[j] - res.truth["t0_ns"]) * 1e-9)
        for i in np.flatnonzero(sw & (fidx == j)):
            dist = np.linalg.norm(uv - tr.uv[i], axis=1)
            dist[~ok] = np.inf
            dist[own[i]] = np.inf
            matched[i] = int(np.argmin(dist))
            assert dist[matched[i]] < 1e-6                               # another landmark, exactly
    # runs: consecutive frames of one track on one other landmark, at most 8 frames long,
    # starting 5-50 px from the true projection (the two may drift apart during the run)
    off = np.linalg.norm(tr.uv - res.extras["uv_true"], axis=1)
    segments = 0
    for tid in np.unique(tr.track_id[sw]):
        m = np.flatnonzero(tr.track_id == tid)
        m = m[np.argsort(fidx[m])]
        key = np.where(kind[m] == 2, matched[m], -1)
        edges = np.flatnonzero(np.diff(key) != 0) + 1
        for seg in np.split(np.arange(len(m)), edges):
            if key[seg[0]] >= 0:
                segments += 1
                assert len(seg) <= 8
                assert 5.0 - 1e-9 <= off[m[seg[0]]] <= 50.0 + 1e-9
    assert 0.95 * o["n_switch_runs"] <= segments <= o["n_switch_runs"]
    # displaced only as a fallback (no other landmark 5-50 px away)
    assert o["n_displaced"] == int((kind == 1).sum()) < 0.2 * o["n_switched"]
    assert sum(r[2] == 2 for r in o["observations"]) == o["n_switched"]


def test_mixed_outliers_default_share():
    res = simulate("figure8", duration=10.0, outliers=0.05, seed=3)
    o = res.truth["outliers"]
    assert o["switch_share"] == 0.25
    assert abs(o["fraction"] - 0.05) < 0.15 * 0.05
    assert 0.1 < o["n_switched"] / o["n_outliers"] < 0.45
    with pytest.raises(VioError):
        simulate("slalom", duration=3.0, outliers=1.5)


# ------------------------------------------------------------------ preset, defaults, CLI
def test_knobs_off_is_the_default_sequence():
    a = simulate("figure8", duration=4.0, seed=1)
    b = simulate("figure8", duration=4.0, seed=1, vibration=0.0, outliers=0.0, max_tracks=150)
    assert np.array_equal(a.seq.imu.accel, b.seq.imu.accel) and np.array_equal(a.seq.imu.gyro, b.seq.imu.gyro)
    assert np.array_equal(a.seq.tracks.uv, b.seq.tracks.uv) and np.array_equal(a.seq.gt.bg, b.seq.gt.bg)
    assert a.truth["outliers"]["n_outliers"] == 0 and a.truth["preset"] is None
    assert a.truth["max_tracks"] == 150


def test_preset_v101like_and_overrides():
    res = simulate("slalom", duration=6.0, preset="v101like")
    t = res.truth
    assert t["preset"] == "v101like" and t["max_tracks"] == 25
    assert t["outliers"]["fraction_requested"] == 0.05 and t["vibration"]["accel_rms_m_s2"] == 0.3
    assert np.linalg.norm(t["gyro_bias_init_rad_s"]) == pytest.approx(0.08)
    _, counts = np.unique(res.seq.tracks.t_ns, return_counts=True)
    assert counts.max() <= 25
    over = simulate("slalom", duration=6.0, preset="v101like", max_tracks=40, vibration=0.1, outliers=0.0)
    assert over.truth["max_tracks"] == 40 and over.truth["vibration"]["accel_rms_m_s2"] == 0.1
    assert over.truth["outliers"]["n_outliers"] == 0
    with pytest.raises(VioError):
        simulate("slalom", duration=3.0, preset="nope")


def test_cli_knobs_reach_the_truth_and_the_words(tmp_path, capsys):
    from vio.datasets.sim import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    out = tmp_path / "K"
    args = p.parse_args(["--route", "figure8", "--duration", "4", "--preset", "v101like",
                         "--max-tracks", "30", "--accel-bias=-0.1,0.1,0.05", "--vibration-hz", "110",
                         "--out", str(out)])
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    t = json.loads(truth_path(out).read_text())
    assert t["max_tracks"] == 30 and t["preset"] == "v101like"
    assert t["accel_bias_init_m_s2"][0] == pytest.approx(-0.1)
    assert t["vibration"]["freq_hz"] == 110 and t["vibration"]["aliased_hz"] == 90
    assert t["outliers"]["n_outliers"] > 0 and isinstance(t["outliers"]["observations"], list)
    for words in ("preset v101like", "shows at 90 Hz (aliased)", "camera pose not perturbed",
                  "initial gyro bias |b| = 0.08 rad/s", "at most 30 per frame", "id-switch runs"):
        assert words in text, words


def test_drive_park_drive_names_the_duration_it_needs():
    from vio.datasets.sim.routes import make_route
    from vio.errors import VioError
    with pytest.raises(VioError) as e:
        make_route("drive_park_drive", 1.4, 16.0, 2.0)
    need = float(str(e.value).split(">= ")[1].split(" s")[0])
    make_route("drive_park_drive", 1.4, need, 2.0)            # the duration it names works
    with pytest.raises(VioError):
        make_route("drive_park_drive", 1.4, need - 0.5, 2.0)
