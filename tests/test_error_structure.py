"""vio.eval.error_structure against known truth: synthetic figure-8 trajectories (closed form,
numpy only, no VIO run) carrying one injected error each (a scale, an offset growing after the
motion onset, a time lag, a body-frame lever arm, a park drift, a jump at an IMU gap, a yaw
drift) must be described by that error with its numbers and point at the right part of the
model; a clean estimate must give no finding. One test of run_error_structure on a run
directory written by hand, with the run before the fix (issue 15, item 3)."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.eval import error_structure as ES
from vio.eval import metrics as M
from vio.eval.metrics import Poses
from vio.eval.tum import write_tum

T0 = 1700000000.0      # absolute stamps exercise float precision
PARK_S = 8.0           # the 8 s parked start
ONSET_JUMP = np.array([0.8, -0.5, 0.2])


def fig8(t, park_s=0.0, period_s=20.0, A=5.0, B=3.0, ramp_s=1.0):
    """A figure-8 (x = A sin phi, y = B sin phi cos phi) with heading along the velocity, some
    roll/pitch and height, parked for park_s seconds first, the phase rate ramping up over
    ramp_s; analytic velocity."""
    u = np.asarray(t, float) - T0
    w = 2 * np.pi / period_s
    d = np.clip(u - park_s, 0, None)
    phi = np.where(d < ramp_s, w * d ** 2 / (2 * ramp_s), w * (d - ramp_s / 2))
    dphi = np.where(d < ramp_s, w * d / ramp_s, w)
    p = np.column_stack([A * np.sin(phi), B * np.sin(phi) * np.cos(phi), 0.4 * np.sin(3 * phi)])
    dp = np.column_stack([A * np.cos(phi), B * np.cos(2 * phi), 1.2 * np.cos(3 * phi)])
    yaw = np.unwrap(np.arctan2(dp[:, 1], dp[:, 0]))
    R = Rotation.from_euler("zyx", np.column_stack([yaw, 0.15 * np.sin(2 * phi), 0.2 * np.sin(3 * phi + 0.5)]))
    return Poses(np.asarray(t, float), p, R.as_quat(scalar_first=True), dp * dphi[:, None])


def gt_stamps(duration=40.0, rate=200.0):
    return T0 + np.arange(int(duration * rate) + 1) / rate


def cam_stamps(duration=38.0, rate=20.0, start=0.5):
    return T0 + start + np.arange(int(duration * rate)) / rate


def rigid(P: Poses, yaw_deg=35.0, shift=(3.0, -2.0, 1.0)) -> Poses:
    """The estimate lives in its own world frame (what SE3 alignment removes)."""
    R = Rotation.from_euler("z", yaw_deg, degrees=True)
    return Poses(P.t_s, R.apply(P.p) + np.asarray(shift), (R * P.R).as_quat(scalar_first=True))


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return 3 * x ** 2 - 2 * x ** 3


def noisy(p, sigma, seed):
    return p + np.random.default_rng(seed).normal(0.0, sigma, p.shape)


def points_at(o):
    return [it["points_at"] for it in o["interpretation"]]


# ----------------------------------------------------------------------------- scale
def test_scale_error_is_measured_and_points_at_initialisation():
    gt = fig8(gt_stamps(), park_s=PARK_S)
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    o = ES.error_structure(rigid(Poses(tc, noisy(1.065 * g.p, 0.003, 1), g.q)), gt)
    assert o["scale_error_pct"] == pytest.approx(6.5, abs=0.05)
    assert o["sim3_scale"] == pytest.approx(1 / 1.065, rel=1e-3)
    assert o["ate_sim3_m"] < 0.01 < 0.15 < o["ate_se3_m"]
    assert o["sim3_gain"] > 0.95
    assert points_at(o) == ["initialisation"]
    because = o["interpretation"][0]["because"]
    assert "6.5 % too large" in because and f"{o['ate_se3_m']:.3f}" in because
    # too small is said so too
    o = ES.error_structure(rigid(Poses(tc, 0.95 * g.p, g.q)), gt)
    assert o["scale_error_pct"] == pytest.approx(-5.0, abs=0.05)
    assert points_at(o) == ["initialisation"] and "5.0 % too small" in o["interpretation"][0]["because"]


# ----------------------------------------------------------------------------- over time
def test_growth_after_motion_onset_is_placed_at_the_onset():
    gt = fig8(gt_stamps(), park_s=PARK_S)
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    # exact while parked, then an offset that grows over the 3 s after the onset and stays
    ramp = smoothstep((tc - T0 - PARK_S) / 3.0)
    est = rigid(Poses(tc, noisy(g.p + ramp[:, None] * ONSET_JUMP, 0.002, 2), g.q))
    o = ES.error_structure(est, gt, events=[(tc[0], tc[0], "initialisation")])
    kinds = {ev["kind"]: ev for ev in o["events"]}
    assert kinds["park"]["t_start_s"] == pytest.approx(tc[0]) and kinds["park"]["t_end_s"] - T0 == pytest.approx(PARK_S, abs=0.1)
    onset = kinds["motion_onset"]
    assert onset["t_start_s"] - T0 == pytest.approx(PARK_S, abs=0.1)
    assert onset["growth_m"] == pytest.approx(np.linalg.norm(ONSET_JUMP), rel=0.1)
    assert onset["share"] > 0.6 and onset["concentration"] > 5
    assert kinds["park"]["growth_m"] < 0.02              # nothing grows while parked
    gm = o["grows_most"]
    assert gm["kind"] == "motion_onset" and gm["t_s"] - T0 == pytest.approx(PARK_S, abs=0.1)
    top = o["interpretation"][0]
    assert top["points_at"] == "initialisation" and top["t_s"] - T0 == pytest.approx(PARK_S, abs=0.1)
    # the sentence carries the numbers: share, metres, where (seconds from the first pose)
    t_rel = onset["t_start_s"] - tc[0]
    assert f"{onset['share'] * 100:.0f} % of the error growth" in top["because"]
    assert f"motion onset at t = {t_rel:.1f} s" in top["because"] and "after the initialisation" in top["because"]
    # the segments partition the run at the events
    seg = o["segments"]
    assert seg[0]["t_start_s"] == pytest.approx(tc[0]) and seg[-1]["t_end_s"] == pytest.approx(tc[-1])
    assert all(a["t_end_s"] == b["t_start_s"] for a, b in zip(seg[:-1], seg[1:]))
    assert sum(s["growth_m"] for s in seg) == pytest.approx(o["error_growth_total_m"], rel=1e-9)
    assert "timing" not in " ".join(points_at(o)) and "extrinsics" not in points_at(o)


def test_onset_jump_does_not_hide_a_scale_error_after_it():
    """The issue's case: a 6.5 % scale error AND a jump around the motion onset; the jump biases
    the whole-run Sim3, the scale after the onset window is still found."""
    gt = fig8(gt_stamps(), park_s=PARK_S)
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    ramp = smoothstep((tc - T0 - PARK_S) / 3.0)
    p = g.p[0] + 1.065 * (g.p - g.p[0]) + ramp[:, None] * np.array([1.0, -0.6, 0.3])
    o = ES.error_structure(rigid(Poses(tc, noisy(p, 0.005, 3), g.q)), gt)
    assert o["sim3_gain"] < ES.SIM3_GAIN_MIN                     # the whole run hides it
    sa = o["scale_after_event"]
    assert sa["kind"] == "motion_onset" and sa["scale_error_pct"] == pytest.approx(6.5, abs=0.1)
    assert points_at(o) == ["initialisation", "initialisation"]
    text = " | ".join(it["because"] for it in o["interpretation"])
    assert "motion onset at t = 7.5 s" in text and "6.5 % too large after the motion onset window" in text


def test_park_drift_points_at_zero_velocity():
    gt = fig8(gt_stamps(), park_s=PARK_S)
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    drift = np.clip((tc - tc[0]) / (T0 + PARK_S - tc[0]), 0, 1)[:, None] * np.array([0.25, 0.15, 0.0])
    o = ES.error_structure(rigid(Poses(tc, noisy(g.p + drift, 0.002, 4), g.q)), gt)
    assert points_at(o)[0] == "park (zero-velocity)"
    park = [ev for ev in o["events"] if ev["kind"] == "park"][0]
    assert park["growth_m"] == pytest.approx(np.hypot(0.25, 0.15), rel=0.1)


def test_jump_at_a_given_imu_gap_points_at_the_gap():
    gt = fig8(gt_stamps())
    tc = cam_stamps()
    g = fig8(tc)
    jump = smoothstep(tc - T0 - 20.0)[:, None] * np.array([0.0, 0.4, 0.0])
    est = rigid(Poses(tc, noisy(g.p + jump, 0.002, 5), g.q))
    o = ES.error_structure(est, gt, events=[(T0 + 20.0, T0 + 21.0, "imu_gap")])
    assert points_at(o) == ["imu gap"]
    assert o["interpretation"][0]["size_m"] == pytest.approx(0.4, rel=0.1)
    # without the event the same jump is not attributed to a gap
    assert "imu gap" not in points_at(ES.error_structure(est, gt))


def test_yaw_drift_is_measured():
    gt = fig8(gt_stamps())
    tc = cam_stamps()
    g = fig8(tc)
    th = np.radians(3.0) * (tc - tc[0]) / (tc[-1] - tc[0])
    Rz = Rotation.from_rotvec(np.outer(th, [0.0, 0.0, 1.0]))
    est = rigid(Poses(tc, Rz.apply(g.p - g.p[0]) + g.p[0], (Rz * g.R).as_quat(scalar_first=True)))
    o = ES.error_structure(est, gt)
    assert o["rotation"]["yaw_drift_deg"] == pytest.approx(3.0, abs=0.05)
    assert o["rotation"]["yaw_r2"] > 0.99
    assert points_at(o) == ["yaw drift (gyroscope bias)"] and "+3.00 deg" in o["interpretation"][0]["because"]


# ----------------------------------------------------------------------------- speed
@pytest.mark.parametrize("lag_s", [0.010, -0.008])
def test_time_lag_gives_speed_slope_and_points_at_timing(lag_s):
    """est(t) = gt(t - lag). metrics' slope is of |error| (a norm), so it is +|lag| whatever the
    sign; the sign is the pose lag's: lag > 0 = the poses lag the truth = camera stamps later
    than the td in use assumes, td must move by -lag (t_imu = t_cam + td). The issue's camera
    8 ms EARLY (td = +8 ms, held at 0) is lag = -8 ms."""
    gt = fig8(gt_stamps())
    tc = cam_stamps()
    g = fig8(tc - lag_s)
    o = ES.error_structure(rigid(Poses(tc, noisy(g.p, 0.002, 6), g.q)), gt)
    f = o["error_vs_speed"]
    assert f["slope_s"] == pytest.approx(abs(lag_s), rel=0.1)          # positive: a magnitude
    assert abs(f["intercept_m"]) < 0.003 and f["r2"] > 0.9
    assert o["pose_lag"]["lag_s"] == pytest.approx(lag_s, abs=2e-4)
    assert o["td_correction_s"] == pytest.approx(-lag_s, abs=2e-4)
    assert o["static_and_lag_fit"]["lag_s"] == pytest.approx(lag_s, rel=0.1)
    assert points_at(o) == ["missing timing effect"]
    because = o["interpretation"][0]["because"]
    words = "later" if lag_s > 0 else "earlier"
    lag = o["pose_lag"]["lag_s"]
    assert f"camera stamps are {abs(lag) * 1e3:.2f} ms {words}" in because
    assert f"td {-lag * 1e3:+.2f} ms" in because and f"slope {f['slope_s'] * 1e3:.2f}" in because


def test_body_frame_lever_arm_gives_intercept_and_points_at_extrinsics():
    gt = fig8(gt_stamps())
    tc = cam_stamps()
    g = fig8(tc)
    lever = np.array([0.10, -0.06, 0.04])
    o = ES.error_structure(rigid(Poses(tc, noisy(g.p + g.R.apply(lever), 0.002, 7), g.q)), gt)
    f = o["error_vs_speed"]
    assert f["intercept_m"] > 0.05 and f["intercept_m"] / f["intercept_stderr_m"] > ES.INTERCEPT_Z_MIN
    bf = o["static_and_lag_fit"]
    assert np.allclose(bf["lever_m"], lever, atol=0.003)
    assert abs(bf["lag_s"]) < 1e-3 and bf["lever_explained"] > 0.9
    # a forward lever arm also correlates with speed: it must not be called a time offset
    assert points_at(o) == ["extrinsics"]
    because = o["interpretation"][0]["because"]
    assert f"{f['intercept_m'] * 1e3:.0f} +-" in because and "+10.0, -6.0, +4.0 cm" in because


# ----------------------------------------------------------------------------- clean
@pytest.mark.parametrize("park_s,sigma,seed", [(0.0, 0.003, 8), (PARK_S, 0.003, 9), (PARK_S, 0.01, 10)])
def test_clean_estimate_has_no_finding(park_s, sigma, seed):
    gt = fig8(gt_stamps(), park_s=park_s)
    tc = cam_stamps()
    g = fig8(tc, park_s=park_s)
    o = ES.error_structure(rigid(Poses(tc, noisy(g.p, sigma, seed), g.q)), gt)
    assert o["interpretation"] == []
    assert abs(o["scale_error_pct"]) < 0.1 and o["ate_se3_m"] < 2 * sigma
    assert abs(o["rotation"]["yaw_drift_deg"]) < 0.01
    assert o["grows_most"]["kind"] == "chunk" and "no event concentrates" in o["grows_most"]["sentence"]
    json.dumps(o)                                     # serialisable as it is


def test_ground_truth_without_velocity_still_finds_the_park():
    gt = fig8(gt_stamps(), park_s=PARK_S)
    gt = Poses(gt.t_s, noisy(gt.p, 0.001, 11), gt.q)      # mocap: positions only, 1 mm noise
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    o = ES.error_structure(rigid(Poses(tc, g.p, g.q)), gt)
    kinds = [(ev["kind"], round(ev["t_start_s"] - T0, 1)) for ev in o["events"]]
    assert kinds == [("park", 0.5), ("motion_onset", 8.0)]


def test_bad_event_refused():
    gt = fig8(gt_stamps())
    tc = cam_stamps()
    with pytest.raises(VioError, match="bad interval"):
        ES.error_structure(fig8(tc), gt, events=[(T0 + 5.0, T0 + 4.0, "imu_gap")])


# ----------------------------------------------------------------------------- a run directory
def _write_run(run, est: Poses, summary: dict):
    run.mkdir(parents=True, exist_ok=True)
    write_tum(run / "trajectory.tum", est, header="timestamp tx ty tz qx qy qz qw")
    (run / "summary.json").write_text(json.dumps(summary))


def test_run_error_structure_with_baseline(tmp_path):
    gt = fig8(gt_stamps(), park_s=PARK_S)
    tc = cam_stamps()
    g = fig8(tc, park_s=PARK_S)
    ramp = smoothstep((tc - T0 - PARK_S) / 3.0)
    after = g.p[0] + 1.065 * (g.p - g.p[0]) + ramp[:, None] * np.array([1.0, -0.6, 0.3])
    keep = np.abs(tc - (T0 + 30.0)) > 0.4                  # a 0.8 s hole in the poses at t = 30 s
    est_after = rigid(Poses(tc, noisy(after, 0.005, 12), g.q)).subset(np.nonzero(keep)[0])
    summary = {"td_mode": "online", "models": ["time_offset"], "td_final_s": 0.00795, "td_sigma_s": 0.00009,
               "initialisation": "static", "init_time_s": 0.0, "clock_steps": [],
               "reinitialisations": [{"t_s": 25.0, "reason": "test", "anchored_at_s": 24.0}],
               "counters": {"imu0:gap_seconds": 0.25}}
    _write_run(tmp_path / "after", est_after, summary)
    # before the fix: the same, lagging by -8 ms (camera 8 ms early, td held at 0), and worse
    gb = fig8(tc + 0.008, park_s=PARK_S)
    before = gb.p[0] + 1.09 * (gb.p - gb.p[0]) + ramp[:, None] * np.array([1.3, -0.8, 0.4])
    est_before = rigid(Poses(tc, noisy(before, 0.005, 13), gb.q))
    _write_run(tmp_path / "before", est_before, dict(summary, td_mode="fixed", models=[], reinitialisations=[]))

    out = ES.run_error_structure(tmp_path / "after", gt, tmp_path / "before")
    ate = lambda P: float(np.sqrt(np.mean(M.ate(M.associate(P, gt), "se3").trans_err_m ** 2)))
    assert out["ate_after_m"] == pytest.approx(ate(est_after), rel=1e-6)
    assert out["ate_before_m"] == pytest.approx(ate(est_before), rel=1e-6)
    assert out["ate_before_m"] > out["ate_after_m"] > 0.5 * out["ate_before_m"]
    assert out["ratio"] == pytest.approx(out["ate_after_m"] / out["ate_before_m"])
    assert out["fix_helped_less_than_half"] is True
    # events read from the run: the initialisation at the first pose, the re-initialisation at
    # first pose - init_time_s + t_s, the hole in trajectory.tum
    ev = {e["kind"]: e for e in out["events_from_run"]}
    assert ev["initialisation"]["t_start_s"] == pytest.approx(tc[0], abs=1e-6)
    assert ev["reinitialisation"]["t_start_s"] == pytest.approx(tc[0] + 25.0, abs=1e-6)
    assert ev["pose_gap"]["t_start_s"] - T0 == pytest.approx(29.6, abs=0.06)
    assert ev["pose_gap"]["t_end_s"] - T0 == pytest.approx(30.4, abs=0.06)
    s = out["structure"]
    assert s["scale_after_event"]["scale_error_pct"] == pytest.approx(6.5, abs=0.15)
    text = "\n".join(out["findings"])
    assert out["findings"][0].startswith(f"the fix took the ATE (SE3) from {out['ate_before_m']:.3f} to "
                                         f"{out['ate_after_m']:.3f} m (ratio {out['ratio']:.2f}): it helped less than half")
    assert "1. points at initialisation" in text and "2. points at initialisation" in text
    assert "motion onset at t = 7.5 s" in text and "6.5 % too large" in text
    assert "0.25 s of IMU gaps" in text                      # counted, not placed: said so
    json.dumps(out)

    # a fix that more than halves the ATE; and no baseline
    _write_run(tmp_path / "worse", rigid(Poses(tc, g.p[0] + 1.5 * (g.p - g.p[0]), g.q)), summary)
    out2 = ES.run_error_structure(tmp_path / "after", gt, tmp_path / "worse")
    assert out2["fix_helped_less_than_half"] is False and out2["ratio"] < 0.5 and "more than halved" in out2["findings"][0]
    out3 = ES.run_error_structure(tmp_path / "after", gt)
    assert out3["ate_before_m"] is None and out3["fix_helped_less_than_half"] is None
    assert out3["findings"][0].startswith("1. points at initialisation")


def test_run_error_structure_refuses_a_non_run(tmp_path):
    gt = fig8(gt_stamps())
    with pytest.raises(VioError, match="trajectory.tum"):
        ES.run_error_structure(tmp_path, gt)
    write_tum(tmp_path / "trajectory.tum", fig8(cam_stamps()))
    with pytest.raises(VioError, match="summary.json"):
        ES.run_error_structure(tmp_path, gt)
