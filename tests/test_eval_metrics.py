"""The metrics core against analytic truth: alignment recovers known transforms, ATE is zero
for a transformed copy, association refuses to extrapolate, RPE is invariant to global
transforms, and the worked error-vs-speed table fits exactly as published in issue 5."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.eval import metrics as M
from test_eval_synth import T0, camera_stamps, estimate, gt_stamps, slalom, transform


def test_worked_table_error_vs_speed():
    v = [0.8, 1.4, 2.2, 3.4]
    e = [0.014, 0.022, 0.032, 0.047]
    f = M.fit_error_vs_speed(v, e)
    assert abs(f["slope_s"] * 1e3 - 12.65) <= 0.05
    assert abs(f["intercept_m"] * 1e3 - 4.08) <= 0.05
    assert max(abs(r) for r in f["residuals_m"]) < 0.25e-3
    assert f["n_segments"] == 4 and f["r2"] > 0.999
    # the ratio e/v is NOT the slope when b != 0
    assert abs(np.mean(np.array(e) / np.array(v)) - f["slope_s"]) > 1e-3


def test_fit_refuses_without_speed_spread():
    f = M.fit_error_vs_speed([2.0, 2.0, 2.0], [0.01, 0.02, 0.03])
    assert f["slope_s"] is None and "same speed" in f["reason"]
    assert M.fit_error_vs_speed([1.0, 2.0], [0.01, 0.02])["slope_s"] is None


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_known_transform(with_scale):
    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 3)) * [5, 3, 1]
    R = Rotation.from_euler("zyx", [40, -10, 7], degrees=True).as_matrix()
    s = 1.7 if with_scale else 1.0
    y = s * x @ R.T + [1.0, -2.0, 3.0]
    A = M.umeyama(x, y, with_scale=with_scale)
    assert np.allclose(A.R, R, atol=1e-10) and np.allclose(A.t, [1, -2, 3], atol=1e-9)
    assert A.s == pytest.approx(s, rel=1e-12)


def test_umeyama_degenerate_line_raises():
    x = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(VioError, match="degenerate"):
        M.umeyama(x, x + 1)


def test_4dof_recovers_yaw_and_ignores_tilt():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(300, 3)) * [6, 4, 0.5]
    Rz = Rotation.from_euler("z", 73, degrees=True).as_matrix()
    y = x @ Rz.T + [3, 4, 5]
    A = M.align_4dof(x, y)
    assert A.to_dict()["yaw_deg"] == pytest.approx(73.0, abs=1e-9)
    assert np.allclose(A.t, [3, 4, 5], atol=1e-9)
    # a roll of the estimate is NOT removed by 4-DoF (it is observable through gravity)
    Rx = Rotation.from_euler("x", 5, degrees=True).as_matrix()
    y2 = x @ (Rz @ Rx).T
    e4 = np.linalg.norm(M.align_4dof(x, y2).apply(M.Poses(np.arange(300.0), x, np.tile([1, 0, 0, 0], (300, 1)))).p - y2, axis=1)
    e6 = np.linalg.norm(M.umeyama(x, y2).apply(M.Poses(np.arange(300.0), x, np.tile([1, 0, 0, 0], (300, 1)))).p - y2, axis=1)
    assert e6.max() < 1e-9 and e4.max() > 0.05


def test_ate_zero_for_transformed_copy_and_interpolated_gt():
    gt = slalom(gt_stamps())
    est = estimate(camera_stamps(), yaw_deg=50.0, shift=(10.0, 5.0, -2.0))
    ev = M.evaluate(est, gt)
    # GT at 200 Hz linear interpolation of a smooth curve: sub-millimetre
    assert ev.to_dict()["ate_rmse_m"] < 5e-4
    assert ev.to_dict()["ate_4dof_rmse_m"] < 5e-4
    assert ev.ate["se3"].alignment.to_dict()["yaw_deg"] == pytest.approx(-50.0, abs=0.01)
    assert ev.assoc.n_outside == 0 and len(ev.assoc.est) == len(est)


def test_association_interpolates_not_nearest():
    # GT at 10 Hz, estimate stamps mid-way between GT samples, estimate = exact truth.
    # Nearest-neighbour pairing would produce an error ~ v * 0.05 s = 10 cm.
    gt_t = T0 + np.arange(0, 20.0, 0.1)
    t_est = T0 + 1.05 + np.arange(0, 15.0, 0.1)
    gt = slalom(gt_t)
    lin = M.Poses(gt_t, gt.p, gt.q, gt.v)
    assoc = M.associate(slalom(t_est), lin, max_gap_s=0.2)
    err = np.linalg.norm(assoc.gt.p - assoc.est.p, axis=1)
    assert err.max() < 0.02   # only the chord error of linear interpolation
    # exactly linear motion is reproduced exactly
    line = M.Poses(gt_t, np.column_stack([gt_t - T0, 2 * (gt_t - T0), np.zeros_like(gt_t)]), np.tile([1.0, 0, 0, 0], (gt_t.size, 1)))
    a2 = M.associate(M.Poses(t_est, np.column_stack([t_est - T0, 2 * (t_est - T0), 0 * t_est]), np.tile([1.0, 0, 0, 0], (t_est.size, 1))), line, max_gap_s=0.2)
    assert np.allclose(a2.gt.p, a2.est.p, atol=1e-6)


def test_association_counts_outside_and_refuses_extrapolation():
    gt = slalom(T0 + np.arange(0, 10.0, 0.005))
    est = slalom(T0 - 1.0 + np.arange(0, 12.0, 0.05))     # starts 1 s before, ends 1 s after
    a = M.associate(est, gt)
    inside = (est.t_s >= gt.t_s[0]) & (est.t_s <= gt.t_s[-1])
    assert a.n_outside == int((~inside).sum()) > 30
    assert len(a.est) == int(inside.sum())
    with pytest.raises(VioError, match="extrapolate"):
        M.interpolate_poses(gt, [T0 + 10.5])
    with pytest.raises(VioError, match="ground-truth span"):
        M.associate(slalom(T0 + 100 + np.arange(10.0)), gt)


def test_association_skips_gt_gaps():
    t = T0 + np.arange(0, 10.0, 0.01)
    t = t[(t < T0 + 4.0) | (t > T0 + 5.0)]          # a 1 s hole
    gt = slalom(t)
    est = slalom(T0 + np.arange(0.5, 9.5, 0.05))
    a = M.associate(est, gt, max_gap_s=0.1)
    lo, hi = t[t < T0 + 4.0][-1], t[t > T0 + 5.0][0]    # the GT samples bracketing the hole
    assert a.n_in_gap == int(np.sum((est.t_s > lo) & (est.t_s < hi))) > 10
    assert len(a.est) + a.n_in_gap == len(est)


def test_nonincreasing_stamps_rejected():
    gt = slalom(gt_stamps(5.0))
    est = slalom(T0 + np.array([1.0, 2.0, 2.0, 3.0]))
    with pytest.raises(VioError, match="strictly increasing"):
        M.associate(est, gt)


def test_rpe_invariant_to_global_transform_and_detects_scale_drift():
    t = camera_stamps(30.0)
    gt = slalom(t)
    est = transform(slalom(t), yaw_deg=80.0, rp_deg=(10.0, -5.0), shift=(3, 3, 3))
    r = M.rpe(est, gt, [10.0, 20.0])
    for k in ("10", "20"):
        assert r["per_length"][k]["n"] > 100
        assert r["per_length"][k]["trans_max_m"] < 1e-9 and r["per_length"][k]["rot_max_deg"] < 1e-6
    # a 1 % scale error gives 1 % translation drift at every length (on a straight path,
    # where the chord equals the travelled distance)
    u = t - t[0]
    line = M.Poses(t, np.column_stack([2 * u + 0.3 * np.sin(u), 0.5 * u, 0 * u]), gt.q)
    drift = M.Poses(t, line.p * 1.01, gt.q)
    r = M.rpe(drift, line, [10.0, 20.0])
    assert r["per_length"]["10"]["trans_pct_mean"] == pytest.approx(1.0, abs=0.02)
    assert r["per_length"]["20"]["trans_pct_mean"] == pytest.approx(1.0, abs=0.02)
    # a constant yaw-rate drift gives a rotation error growing with length
    yaw = Rotation.from_euler("z", np.radians(0.5) * (t - t[0])[:, None])   # 0.5 deg/s
    rot = M.Poses(t, gt.p, (yaw * gt.R).as_quat(scalar_first=True))
    r = M.rpe(rot, gt, [10.0, 40.0])
    assert r["per_length"]["40"]["rot_mean_deg"] > 3 * r["per_length"]["10"]["rot_mean_deg"] > 0


def test_rpe_lengths_rule():
    assert M.rpe_lengths(250.0) == ([10.0, 20.0, 30.0, 40.0, 50.0], "metres")
    L, mode = M.rpe_lengths(60.0)
    assert mode == "percent_of_length" and L == [6.0, 12.0, 18.0, 24.0, 30.0]


def test_error_vs_speed_recovers_injected_offset():
    # estimate = truth delayed by 12 ms: per-segment error ~ 12 ms * v
    gt = slalom(gt_stamps())
    est = estimate(camera_stamps(), td_err_s=-0.012, noise_m=0.0005, seed=2, yaw_deg=20.0)
    ev = M.evaluate(est, gt, segment_s=1.0)
    f = ev.error_vs_speed
    assert f["n_segments"] >= 25
    # SE3 alignment absorbs part of the offset error; most of it remains as slope
    assert 0.010 < f["slope_s"] < 0.013, f
    assert f["r2"] > 0.8 and abs(f["intercept_m"]) < 0.003
    # no offset: no slope
    est0 = estimate(camera_stamps(), td_err_s=0.0, noise_m=0.0005, seed=2, yaw_deg=20.0)
    f0 = M.evaluate(est0, gt, segment_s=1.0).error_vs_speed
    assert abs(f0["slope_s"]) < 0.001


def test_pose_lag_recovers_a_pure_time_shift():
    gt = slalom(gt_stamps())
    # the estimate shows the truth of 12 ms earlier (poses late, as with camera stamps 12 ms
    # late and td fixed at 0): lag = +12 ms, and the aligned error vanishes at that lag
    est = estimate(camera_stamps(), td_err_s=-0.012, yaw_deg=25.0)
    r = M.pose_lag(est, gt)
    assert r["lag_s"] == pytest.approx(0.012, abs=2e-5)
    assert r["rmse_at_lag_m"] < 1e-3 < 0.01 < r["rmse_at_zero_m"]
    assert M.pose_lag(estimate(camera_stamps(), td_err_s=0.007), gt)["lag_s"] == pytest.approx(-0.007, abs=2e-5)
    # beyond the search range: no value, and it says why
    far = M.pose_lag(estimate(camera_stamps(), td_err_s=-0.3), gt, max_lag_s=0.05)
    assert far["lag_s"] is None and "bound" in far["reason"]
