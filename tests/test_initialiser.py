"""The initialisation driver of `vio run` (vio.initializer) end to end on the simulator, one
test per path, each against the simulator's truth:
  from motion   - a figure-8 that starts moving at 2 m/s initialises within ~3 s of data,
                  with the true scale (ATE small) and td recovered from td_init = 0;
  static        - a parked start with rotor vibration and a 0.08 rad/s gyro bias initialises
                  statically at the first frames;
  parked + bias - a parked start with a 0.2 m/s^2 accelerometer bias stays parked (< 5 cm);
  give up       - a constant-velocity corridor (no acceleration, no still period) stops after
                  init.give_up_after_s with a one-line reason, not after the whole sequence."""
from __future__ import annotations

import vio  # noqa: F401  (single-threaded BLAS first)
import numpy as np
import pytest

from vio.pipeline import run_sequence
from vio.errors import VioError
from vio.datasets.sim import core as sim_core

NO_OUT = {"output": {"mcap": False, "progress": False}}


def _ate_m(seq, run_dir, skip_s=0.0):
    """Position RMSE after a rigid (SE3, Umeyama without scale) alignment, m."""
    est = np.loadtxt(run_dir / "trajectory.tum", comments="#")
    est = est[est[:, 0] >= est[0, 0] + skip_s]
    gt = seq.gt
    tg = gt.t_ns * 1e-9
    P = np.stack([np.interp(est[:, 0], tg, gt.p[:, k]) for k in range(3)], 1)
    Q = est[:, 1:4]
    mp, mq = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - mp).T @ (Q - mq))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    E = (Q - mq) @ R.T + mp - P
    return float(np.sqrt(np.mean(np.sum(E ** 2, 1))))


def _figure8_from_motion(tmp_path, td_ms, duration):
    """A 2 m/s figure-8 that is moving at its first frame, camera td_ms off, run from td 0."""
    sim = sim_core.simulate(route="figure8", speed=2.0, duration=duration, still_start_s=0.0,
                            seed=3, effects=[f"time_offset:td_ms={td_ms:g}"])
    d = sim.write(tmp_path / "seq")
    return sim, run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)


@pytest.mark.slow
def test_motion_start_figure8(tmp_path):
    sim, s = _figure8_from_motion(tmp_path, -12, 10.0)
    assert s["initialisation"] == "motion"
    # strict JSON: a sigma the search could not give is null, not NaN (jq and JavaScript
    # refuse NaN)
    import json

    def refuse(c):
        raise ValueError(f"summary.json has {c}")
    strict = json.loads((tmp_path / "run" / "summary.json").read_text(), parse_constant=refuse)
    # the search is refined on this motion (measured -11.6 +- 1.8 ms): the sigma is a real
    # number in the file, and the value it goes with is the injected -12 ms within it
    ini = strict["init_details"]
    assert isinstance(ini["td_found_sigma_s"], float) and 0 < ini["td_found_sigma_s"] < 3e-3, ini
    assert abs(ini["td_found_s"] - (-0.012)) < max(1e-3, 3 * ini["td_found_sigma_s"]), ini
    assert s["init_decided_at_s"] <= 3.6, s["init_details"]
    assert s["init_details"]["scale_rel_sigma"] <= 0.1
    # the start window (after a motion start) ends once the velocity, and so the scale, is
    # pinned: a 2 m/s figure-8 does not need its full window.start_span_s
    assert s["start_window_s"] is not None and s["start_window_s"] < 6.0, s["start_window_s"]
    # td is known to ~0.3 ms here, above window.td_window_sigma_ms: the td window holds
    assert s["counters"]["frames_td_window"] > 0.5 * s["frames"], s["counters"]
    ate = _ate_m(sim.seq, tmp_path / "run")
    assert ate < 0.15, ate
    assert abs(s["td_final_s"] - (-0.012)) < max(1.5e-3, 3 * s["td_sigma_s"])


@pytest.mark.slow
def test_parked_start_with_rotor_vibration_initialises_statically(tmp_path):
    sim = sim_core.simulate(route="slalom", speed=1.4, duration=8.0, still_start_s=3.0,
                            seed=4, vibration=0.3, gyro_bias=0.08)
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert s["initialisation"] == "static"
    assert s["init_time_s"] < 0.5
    est = np.loadtxt(tmp_path / "run" / "trajectory.tum", comments="#")
    park = est[est[:, 0] < sim.seq.frames.t_ns[0] * 1e-9 + 2.5]
    assert np.max(np.linalg.norm(park[:, 1:4] - park[0, 1:4], axis=1)) < 0.05


@pytest.mark.slow
def test_parked_start_with_accel_bias_stays_parked(tmp_path):
    # the parked estimate used to climb 2 m with a 0.1 m/s^2 bias (zero-velocity test never
    # fired); the bias along gravity is what a still IMU sees and is now removed at init
    sim = sim_core.simulate(route="slalom", speed=1.4, duration=10.0, still_start_s=8.0,
                            seed=5, accel_bias="0.05,-0.05,0.19")
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, **NO_OUT)
    assert s["initialisation"] == "static"
    est = np.loadtxt(tmp_path / "run" / "trajectory.tum", comments="#")
    park = est[est[:, 0] < sim.seq.frames.t_ns[0] * 1e-9 + 7.5]
    drift = np.max(np.linalg.norm(park[:, 1:4] - park[0, 1:4], axis=1))
    assert drift < 0.05, drift


@pytest.mark.slow
def test_gives_up_early_with_the_reason(tmp_path):
    sim = sim_core.simulate(route="corridor", speed=1.5, duration=20.0, still_start_s=0.0, seed=6)
    d = sim.write(tmp_path / "seq")
    cfg = {"init": {"give_up_after_s": 4.0}}
    cfg.update(NO_OUT)
    with pytest.raises(VioError) as e:
        run_sequence(d, tmp_path / "run", progress=False, **cfg)
    msg = str(e.value)
    assert "could not initialise in the first 4 s" in msg
    assert "acceleration" in msg or "parallax" in msg
    assert "\n" not in msg


@pytest.mark.slow
def test_vibrating_park_mid_run_is_parked_and_raises_no_clock_step(tmp_path):
    # rotor vibration at 113 Hz (not a multiple of the 20 Hz frame rate, so no stroboscopic
    # luck): once made the zero-velocity test flicker over the park and the +-6 ms gyro means
    # put 20 px/s of made-up image velocity on a parked camera; a false 5 s "clock step"
    # followed and td ran off to -4 s
    sim = sim_core.simulate(route="drive_park_drive", speed=1.4, duration=20.0, still_start_s=2.0,
                            seed=0, vibration=0.3, vibration_hz=113.0,
                            effects=["time_offset:td_ms=-12"])
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    gt = sim.seq.gt
    tg = gt.t_ns * 1e-9
    ft = sim.seq.frames.t_ns * 1e-9
    parked = np.interp(ft, tg, np.linalg.norm(gt.v, axis=1)) < 1e-3
    assert s["counters"]["static_intervals"] >= 0.8 * parked.sum()
    assert s["clock_steps"] == []
    assert abs(s["td_final_s"] + 0.012) < max(2e-3, 3 * s["td_sigma_s"]), s["td_final_words"]
    # the mid-run park (after the drive began) stays put
    moving = np.nonzero(~parked)[0]
    mid = parked & (np.arange(len(ft)) > moving[0])
    t_mid = ft[mid] - s["td_final_s"]
    est = np.loadtxt(tmp_path / "run" / "trajectory.tum", comments="#")
    sel = (est[:, 0] > t_mid.min() + 0.3) & (est[:, 0] < t_mid.max() - 0.3)
    assert sel.sum() > 50
    drift = np.max(np.linalg.norm(est[sel, 1:4] - est[sel][0, 1:4], axis=1))
    assert drift < 0.05, drift


@pytest.mark.slow
def test_large_offset_from_a_motion_start_is_found_before_the_window_commits(tmp_path):
    # a buffered USB camera, 250 ms late, on a platform already moving: with a +-60 ms
    # search the window starts at td 0 and the td it then needs comes as false clock steps
    # (measured: ATE 36 m on 24 s); the default +-250 ms rotation scan (init.td_search_ms,
    # a far minimum pinned by the scan since the first frame) finds it first
    sim, s = _figure8_from_motion(tmp_path, -250, 12.0)
    assert s["initialisation"] == "motion"
    assert abs(s["init_details"]["td_found_s"] + 0.250) < 0.03, s["init_details"]
    assert s["clock_steps"] == []
    assert abs(s["td_final_s"] + 0.250) < max(1.5e-3, 3 * s["td_sigma_s"]), s["td_final_words"]
    assert _ate_m(sim.seq, tmp_path / "run") < 0.15


@pytest.mark.parametrize("n_frames, wide_ms, long_ms, long_sigma_ms, waited_s, expect_ms", [
    (12, 0.0, None, None, 0.0, 3.0),         # < 8 frames 0.4 s apart, no far evidence: go on
    (12, -240.0, None, None, 0.0, None),     # ... but the window's wide scan sees one: wait
    (60, 0.0, -150.0, 25.0, 0.0, None),      # a far minimum of the long scan, not pinned: wait
    (60, 0.0, -150.0, 25.0, 3.1, 3.0),       # ... for td_far_wait_s at most, then go on
    (60, 0.0, -150.0, 5.0, 0.0, -150.0),     # pinned to <= td_long_max_sigma_ms: taken
    (60, 0.0, -4.0, 2.0, 0.0, 3.0),          # within the near range: the near scan decides
])
def test_a_far_td_is_taken_from_the_scan_since_the_first_frame_once_it_is_pinned(
        monkeypatch, n_frames, wide_ms, long_ms, long_sigma_ms, waited_s, expect_ms):
    import vio.initializer as I
    from vio.configs.loader import load_config
    cfg = load_config(None)
    ic = cfg["init"]
    assert ic["td_search_ms"] > ic["td_search_near_ms"] and ic["td_long_spacing_s"] == 0.4
    assert ic["td_far_wait_s"] == 3.0
    sim = sim_core.simulate(route="figure8", speed=2.0, duration=4.0, still_start_s=0.0, seed=1)
    seq = sim.seq
    # rotations from any fit; the scans themselves are scripted: on the window (4 frames)
    # the near scan finds +3 ms and the wide one the case's wide_ms; the scan since the
    # first frame returns the case's long answer
    monkeypatch.setattr(I, "fit_rotation", lambda a, b, f: (np.eye(3), 0, 0))
    seen = []

    def scan(imu, tk, R_rel, bg, half):
        wide = half == pytest.approx(ic["td_search_ms"] * 1e-3)
        if len(tk) == 4:
            return (wide_ms * 1e-3, 0.005) if wide else (0.003, 0.001)
        assert wide
        seen.append(len(tk))
        return long_ms * 1e-3, long_sigma_ms * 1e-3
    monkeypatch.setattr(I, "td_scan", scan)
    ids = np.arange(20)
    cam_t = np.arange(n_frames) * 0.05
    obs = [(ids, np.zeros((20, 2)))] * n_frames
    ini = I.Initialiser(seq, obs, cam_t, int(seq.imu.t_ns[0]), 460.0, cfg, 0.0, search_td=True)
    ini.first = 0
    f = n_frames - 1
    if waited_s:
        ini._far_since = cam_t[f] - waited_s
    ft = np.array([ini._t_ns(k) for k in (f - 3, f - 2, f - 1, f)], np.int64)
    got = ini._td_from_rotations([f - 3, f - 2, f - 1, f], ft)
    assert (None if got is None else round(got * 1e3, 3)) == expect_ms
    if long_ms is not None:
        assert seen == [int(cam_t[-1] / 0.4) + 1]      # every 0.4 s since the first frame
    else:
        assert seen == []                               # too few frames: not scanned
    if got is None:
        assert "waits" in ini._wait


@pytest.mark.slow
def test_slow_motion_start_with_a_150ms_late_camera_starts_at_the_right_td(tmp_path):
    # a 1.2 m/s figure-8 already moving, camera 150 ms late: one 3 s window's wide rotation
    # scan is broad there (-221, -188, -141, -259, -209, -132 ms in successive windows), so
    # the window started at td 0 and the run paid for it (ATE 0.40 m on 30 s, clean 0.047 m);
    # the scan over everything since the first frame pins it within seconds
    sim = sim_core.simulate(route="figure8", speed=1.2, duration=14.0, still_start_s=0.0,
                            seed=0, effects=["time_offset:td_ms=-150"])
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    assert s["initialisation"] == "motion"
    assert abs(s["init_details"]["td_from_rotations_s"] + 0.150) < 0.010, s["init_details"]
    assert abs(s["td_final_s"] + 0.150) < max(1.5e-3, 3 * s["td_sigma_s"]), s["td_final_words"]
    assert _ate_m(sim.seq, tmp_path / "run") < 0.10


@pytest.mark.slow
def test_a_gentle_motion_start_writes_its_first_seconds_at_the_right_scale(tmp_path):
    # a V1_01-like 1.2 m/s figure-8 (25 tracks, 5 % outliers, vibration, 0.08 rad/s gyro bias)
    # started in motion: the initialisation knows the scale to ~20 %, and by parallax alone
    # the start window's 30 keyframes were only 3.6 s, so the first 3 s left the window before
    # the accelerations had pinned the scale: written 17.5 % short (this seed; 10-17 % on 4 of
    # 10 seeds, ATE up to 0.22 m over 30 s). With its free keyframe slots spread over the rest
    # of its span (window.start_kf_spread), the start window spans its start_span_s (measured:
    # 0.986; 0.997 with the keyframes 0.25 s apart from the start)
    sim = sim_core.simulate(route="figure8", speed=1.2, duration=12.0, still_start_s=0.0, seed=8,
                            preset="v101like", effects=["time_offset:td_ms=-12"])
    d = sim.write(tmp_path / "seq")
    s = run_sequence(d, tmp_path / "run", progress=False, td_init_ms=0.0, **NO_OUT)
    assert s["initialisation"] == "motion" and s["start_window_s"] == pytest.approx(8.0)
    est = np.loadtxt(tmp_path / "run" / "trajectory.tum", comments="#")
    tg = sim.seq.gt.t_ns * 1e-9
    P = np.stack([np.interp(est[:, 0], tg, sim.seq.gt.p[:, k]) for k in range(3)], 1)
    first = est[:, 0] < est[0, 0] + 3.0

    def length(X):
        return float(np.sum(np.linalg.norm(np.diff(X, axis=0), axis=1)))
    ratio = length(est[first, 1:4]) / length(P[first])
    assert abs(ratio - 1.0) < 0.05, ratio
    # no sawtooth: a dropped frame hangs on its keyframe, bent towards where the frame after
    # it ended (vio.estimator.keyframes.bend_dropped); carried by its keyframe alone, a 0.5 s
    # run of dropped frames ended 0.16 m from the next keyframe (measured here: step length
    # against the truth's off by up to 157 mm, median 10 mm; bent: 26 mm, 0.7 mm)
    step = np.abs(np.linalg.norm(np.diff(est[:, 1:4], axis=0), axis=1)
                  - np.linalg.norm(np.diff(P, axis=0), axis=1))
    assert np.median(step) < 3e-3 and step.max() < 0.06, (np.median(step), step.max())
    # fewer keyframes, not more: the window is no more expensive (118 -> 168 of 228 dropped)
    assert s["counters"]["frames_dropped_not_keyframe"] > 0.6 * s["frames"], s["counters"]
