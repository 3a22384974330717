"""Each part of vio/estimator/ on its own, against analytic truth: the prior's operations
(Schur marginalisation = the marginal of the Gaussian, re-opened td independent of the
states), the window-alone td sigma and the clock-step split (= dense inverses), the
clock-step decision rule, the keyframe policy and the start window, the park anchor, the
window layout and two-ray triangulation."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, T, V, X

from vio.configs.loader import load_config
from vio.estimator.factor_set import FactorSet
from vio.estimator.keyframes import TD_WINDOW_EXIT, DroppedFrame, StartWindow, TdWindow, keep_as_keyframe
from vio.estimator.landmarks import ACTIVE, PENDING, Landmarks
from vio.estimator.prior import Prior
from vio.estimator.stillness import Stillness
from vio.estimator.steps import ClockSteps, freeze_before, split_offset
from vio.estimator.timemodel import TimeModel, window_td_sigma
from vio.estimator.window import Keyframe, layout, rows, vision_rows

CFG = load_config()


def _spd(n, seed):
    A = np.random.default_rng(seed).normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def _kf(i, t, tracks=(), xy=None):
    tracks = np.asarray(tracks, np.int64)
    xy = np.zeros((tracks.size, 2)) if xy is None else np.asarray(xy, float)
    return Keyframe(i, t, np.ones(1), 0.0, tracks, xy, np.zeros_like(xy), np.zeros(tracks.size),
                    -np.ones(tracks.size, np.int64))


def test_layout_rows_of_keyframes_and_globals():
    win = [_kf(4, 0.0), _kf(7, 0.1)]
    off, N = layout(win, 2, ext=True)
    assert N == 2 * 15 + 2 + 6
    assert off[X(7)] == (15, 6) and off[V(7)] == (21, 3) and off[B(7)] == (24, 6) and off[T(0)] == (30, 2)
    np.testing.assert_array_equal(rows(off, [V(4), T(0)]), [6, 7, 8, 30, 31])
    np.testing.assert_array_equal(vision_rows(2, 8), list(range(6)) + list(range(15, 21)) + list(range(30, 38)))


def test_prior_marginalise_is_the_marginal_of_the_gaussian():
    H, g = _spd(15 + 15 + 1, 0), np.random.default_rng(1).normal(size=31)
    pr = Prior([X(0), V(0), B(0), X(1), V(1), B(1), T(0)], [6, 3, 6, 6, 3, 6, 1], H.copy(), g.copy(),
               gtsam.Values())
    for k, v in ((X(0), gtsam.Pose3()), (V(0), np.zeros(3)), (B(0), gtsam.imuBias.ConstantBias())):
        pr.lin.insert(k, v)
    pr.marginalise([X(0), V(0), B(0)])
    assert pr.keys == [X(1), V(1), B(1), T(0)] and pr.H.shape == (16, 16)
    C = np.linalg.inv(H)
    mean = C @ g
    # the covariance and mean of the kept variables are unchanged (to the 1e-9 ridge)
    np.testing.assert_allclose(np.linalg.inv(pr.H), C[15:, 15:], rtol=1e-7)
    np.testing.assert_allclose(np.linalg.solve(pr.H, pr.g), mean[15:], rtol=1e-7, atol=1e-12)


def test_prior_system_places_its_blocks_where_the_layout_puts_its_keys():
    # the prior's keys in another order than the layout's, with a gap (window slot 1 is not
    # in the prior) and theta at the end: its H and g must land on the layout's rows (block
    # copies of the contiguous runs), as one fancy-indexed scatter puts them
    win = [_kf(2, 0.0), _kf(5, 0.1), _kf(9, 0.2)]
    off, N = layout(win, 1, ext=False)
    keys = [B(9), X(2), V(2), B(2), T(0), X(9), V(9)]
    dims = [6, 6, 3, 6, 1, 6, 3]
    n = sum(dims)
    H, g = _spd(n, 7), np.random.default_rng(8).normal(size=n)
    vals = gtsam.Values()
    for kf in (2, 9):
        vals.insert(X(kf), gtsam.Pose3())
        vals.insert(V(kf), np.zeros(3))
        vals.insert(B(kf), gtsam.imuBias.ConstantBias())
    vals.insert(T(0), np.zeros(1))
    pr = Prior.at(keys, dims, H.copy(), g.copy(), vals)
    Hl, gl, cost = pr.system(vals, off, N, 1)
    idx = rows(off, keys)
    want = np.zeros((N, N))
    want[np.ix_(idx, idx)] = H
    np.testing.assert_array_equal(Hl, want)
    want_g = np.zeros(N)
    want_g[idx] = g
    np.testing.assert_array_equal(gl, want_g)
    assert cost == 0.0
    assert not Hl[15:30].any() and not Hl[:, 15:30].any()          # slot 1: not in the prior


def test_prior_reopen_td_leaves_td_independent_with_the_given_variance():
    n = 16
    H, g = _spd(n, 2), np.random.default_rng(3).normal(size=n)
    lin = gtsam.Values()
    lin.insert(T(0), np.array([0.004]))
    pr = Prior([X(1), V(1), B(1), T(0)], [6, 3, 6, 1], H.copy(), g.copy(), lin)
    pr.reopen_td(1e-4, td_now=-0.012)
    C = np.linalg.inv(pr.H)
    assert C[15, 15] == pytest.approx(1e-4)
    np.testing.assert_allclose(C[15, :15], 0.0, atol=1e-15)          # no coupling left
    # the states' marginal is the old one with td marginalised out
    np.testing.assert_allclose(C[:15, :15], np.linalg.inv(H)[:15, :15], rtol=1e-9)
    assert pr.g[15] == 0.0 and float(pr.lin.atVector(T(0))[0]) == -0.012
    np.testing.assert_allclose(pr.theta_cov(1), [[1e-4]], rtol=1e-6)


def test_window_td_sigma_is_the_dense_marginal_with_the_other_time_parameters_fixed():
    H = _spd(20, 4)
    th0 = 15                                # td, then 2 more time parameters, then 3 extrinsic dims
    keep = [i for i in range(20) if i not in (16, 17)]
    ref = np.sqrt(np.linalg.inv(H[np.ix_(keep, keep)])[keep.index(th0), keep.index(th0)])
    assert window_td_sigma(H, th0, 3) == pytest.approx(ref, rel=1e-8)


def test_split_offset_is_the_conditional_estimate_of_the_extra_variable():
    N = 12
    H, g = _spd(N + 1, 5), np.random.default_rng(6).normal(size=N + 1)
    x = np.linalg.solve(H, g)
    d, s = split_offset(H, g, N)
    assert d == pytest.approx(x[N], rel=1e-7)
    assert s == pytest.approx(np.sqrt(np.linalg.inv(H)[N, N]), rel=1e-7)


def test_clock_step_rule_needs_consecutive_same_sign_evidence_and_finds_the_change_point():
    tc = dict(CFG["td"], step_frames=3, step_count=2, step_k=6.0, step_min_ms=5.0, step_max_ms=250.0)
    win = [_kf(i, 0.05 * i) for i in range(10)]
    cs = ClockSteps(tc, gate_sigma=0.012)
    # a 40 ms step in the newest 2 frames: the split that isolates exactly them explains most
    truth = {1: 0.030, 2: 0.040, 3: 0.027}
    split = lambda k: (truth.get(k, 0.02), 0.002)                       # noqa: E731
    assert cs.detect(split, win, 10) is None                            # first sighting only
    onset, step = cs.detect(split, win, 10)
    assert onset == pytest.approx(win[-2].t_cam) and step["innovation_s"] == pytest.approx(0.027)
    assert cs.detect(split, win, 10) is None                            # cooldown
    # below k sigma, or flipping sign, never accumulates
    cs2 = ClockSteps(tc, gate_sigma=0.012)
    assert cs2.detect(lambda k: (0.010, 0.002), win, 10) is None
    assert cs2.detect(lambda k: (-0.030, 0.002), win, 10) is None
    assert cs2.detect(lambda k: (0.030, 0.002), win, 10) is None        # sign changed: restarts
    assert cs2.detect(lambda k: (0.030, 0.02), win, 10) is None         # not pinned (> gate)
    assert cs2.steps == []


def test_freeze_before_bakes_the_old_offset_into_the_pre_step_frames():
    a, b = _kf(0, 1.00), _kf(1, 1.05)
    a.coeff = b.coeff = np.array([1.0, 0.02])                           # td, exposure 20 ms
    a.s_lin = b.s_lin = -0.012
    dropped = {0: [DroppedFrame(1.02, np.array([1.0, 0.02]), gtsam.Pose3(), gtsam.Pose3(), 1, 0.4, 2)]}
    th = np.array([-0.012, 0.5])
    freeze_before([a, b], dropped, 1.03, th)
    assert a.t_cam == pytest.approx(1.00 - 0.012 + 0.01) and not a.coeff.any()
    assert a.t_state == pytest.approx(1.00 - 0.012)                     # unchanged until the re-cut
    assert b.t_cam == 1.05 and b.coeff.any()                            # after the onset: free
    assert dropped[0][0][0] == pytest.approx(1.02 - 0.002) and not dropped[0][0][1].any()


def test_time_model_coefficients_and_gate():
    tm = TimeModel(CFG, ["exposure", "clock_drift"], "online", -0.012, t_drift_ref=100.0)
    assert tm.models == ["td", "exposure", "clock_drift"]
    np.testing.assert_allclose(tm.coeff(130.0, 0.004), [1.0, 0.004, 30.0])
    assert tm.gate(0.5 * tm.gate_sigma) == "estimating" and tm.gate(2 * tm.gate_sigma) == "held"
    # hysteresis: entering needs sigma < gate, leaving needs sigma > gate x gate_hysteresis
    h = tm.gate_hysteresis
    assert h > 1
    assert tm.gate(1.1 * tm.gate_sigma) == "held"              # held: 1.1 x the gate keeps it held
    assert tm.gate(0.9 * tm.gate_sigma) == "estimating"
    assert tm.gate(0.5 * (1 + h) * tm.gate_sigma) == "estimating"   # between the two: stays
    assert tm.gate(1.01 * h * tm.gate_sigma) == "held"
    assert tm.gate(0.5 * (1 + h) * tm.gate_sigma) == "held"         # and stays held
    assert tm.excitation(tm.gate_sigma / 2) == pytest.approx(4.0) and tm.excitation(np.inf) == 0.0


def test_gate_holds_td_when_the_imu_sees_constant_velocity():
    """A window that claims to pin td is still held when the IMU says constant velocity
    (spread below td.excitation_imu_spread, rate below td.excitation_min_rate_dps), with the
    same hysteresis as the sigma: leaving needs the IMU below 1/gate_hysteresis x them."""
    tm = TimeModel(CFG, [], "online", 0.0)
    s, r, h = tm.imu_spread, tm.imu_rate, tm.gate_hysteresis
    ok = 0.5 * tm.gate_sigma
    assert tm.gate(ok, (1.0, 0.0)) == "held" and tm.held_by_imu  # constant velocity: held
    assert tm.gate(ok, (1.01 * s, 0.0)) == "estimating"          # a manoeuvre
    assert tm.gate(ok, (0.5 * (1 + 1 / h) * s, 0.0)) == "estimating"   # between: stays
    assert tm.gate(ok, (0.99 * s / h, 0.0)) == "held"
    assert tm.gate(ok, (0.5 * (1 + 1 / h) * s, 0.0)) == "held"   # and stays held
    assert tm.gate(ok, (1.0, 1.01 * r)) == "estimating"          # a steady turn: no spread
    assert tm.gate(2 * tm.gate_sigma, (100.0, 1.0)) == "held"    # the sigma still decides too
    assert not tm.held_by_imu
    assert tm.gate(ok) == "estimating"                           # no IMU figures: sigma alone


def test_imu_motion_excitation_against_known_signals():
    """ImuTerm.motion_excitation on synthetic 200 Hz IMU data of known noise: constant
    velocity reads ~1 (white noise only, whatever the bias), a 0.3 m/s^2 1 Hz acceleration
    reads its RMS over the bin mean's noise, a steady 2 deg/s turn its rate."""
    from vio.datasets.types import ImuCalib
    from vio.estimator.imu_term import ImuTerm
    from vio.factors.imu import ImuBuffer
    rng = np.random.default_rng(3)
    nd_g, nd_a, hz = 1.7e-4, 2.0e-3, 200.0
    cal = ImuCalib(T_BS=np.eye(4), rate_hz=hz, gyroscope_noise_density=nd_g, gyroscope_random_walk=1e-5,
                   accelerometer_noise_density=nd_a, accelerometer_random_walk=1e-3)
    t = np.arange(0, 6.0, 1 / hz)
    sig_g, sig_a = nd_g * np.sqrt(hz), nd_a * np.sqrt(hz)        # per-sample white noise
    bias = gtsam.imuBias.ConstantBias(np.array([0.1, 0.0, 0.0]), np.array([0.01, -0.02, 0.005]))

    def term(gyro, acc):
        g = gyro + np.array([0.01, -0.02, 0.005]) + sig_g * rng.standard_normal((t.size, 3))
        a = acc + np.array([0.1, 0.0, 9.81]) + sig_a * rng.standard_normal((t.size, 3))
        return ImuTerm(CFG["imu"], ImuBuffer(t, g, a), cal)

    zero = np.zeros((t.size, 3))
    spread, rate = term(zero, zero).motion_excitation(0.5, 5.5, bias)
    assert 0.8 < spread < 1.25 and rate < 1e-3
    acc = zero.copy()
    acc[:, 0] = 0.3 * np.sin(2 * np.pi * t)
    b = 2 * CFG["imu"]["rate_window_ms"] * 1e-3
    # a 1 Hz sine over 50 ms bins keeps 99.6 % of its amplitude; one axis of three
    expect = np.sqrt((0.3 ** 2 / 2 * 0.996 ** 2) / 3 + (nd_a / np.sqrt(b)) ** 2) / (nd_a / np.sqrt(b))
    spread, _ = term(zero, acc).motion_excitation(0.5, 5.5, bias)
    assert spread == pytest.approx(expect, rel=0.05) and spread > 10
    turn = zero.copy()
    turn[:, 2] = np.deg2rad(2.0)
    spread, rate = term(turn, zero).motion_excitation(0.5, 5.5, bias)
    assert spread < 1.25 and rate == pytest.approx(np.deg2rad(2.0), rel=0.02)
    assert term(zero, zero).motion_excitation(1.0, 1.1, bias) == (np.inf, np.inf)   # too short


def test_keyframe_policy_parallax_interval_and_thinning():
    wc = dict(CFG["window"], kf_parallax_px=20.0, kf_max_interval_s=0.5)
    f = 400.0
    a = _kf(0, 0.0, [1, 2, 3, 4], np.zeros((4, 2)))
    small = _kf(1, 0.05, [1, 2, 3, 4], np.full((4, 2), 5.0 / f / np.sqrt(2)))      # 5 px
    big = _kf(1, 0.05, [1, 2, 3, 4], np.full((4, 2), 25.0 / f / np.sqrt(2)))       # 25 px
    late = _kf(1, 0.6, [1, 2, 3, 4], np.zeros((4, 2)))
    thin = _kf(1, 0.05, [1, 9], np.zeros((2, 2)))
    assert not keep_as_keyframe(a, small, wc, f)
    assert keep_as_keyframe(a, big, wc, f) and keep_as_keyframe(a, late, wc, f)
    assert keep_as_keyframe(a, thin, wc, f)
    small.static = True
    assert keep_as_keyframe(a, small, wc, f)
    # a minimum interval (the start window's) drops a frame that moved enough but too soon,
    # not one whose tracks thinned out, nor a parked one
    assert keep_as_keyframe(a, big, wc, f, min_interval_s=0.04)
    assert not keep_as_keyframe(a, big, wc, f, min_interval_s=0.25)
    assert keep_as_keyframe(a, thin, wc, f, min_interval_s=0.25)
    assert keep_as_keyframe(a, small, wc, f, min_interval_s=0.25)


def test_start_window_spreads_its_free_keyframe_slots_over_the_rest_of_its_span():
    wc = dict(CFG["window"], size=10, start_size=30, start_span_s=8.0, kf_max_interval_s=0.5,
              start_kf_spread=True)
    sw = StartWindow(wc)
    sw.begin(0.0, moving=False)
    assert sw.min_interval_s(12, 1.0) == 0.0            # a static start: no start window
    sw.begin(0.0, moving=True)
    assert sw.min_interval_s(10, 4.0) == pytest.approx(4.0 / 20)   # 20 slots for the last 4 s
    assert sw.min_interval_s(26, 6.0) == pytest.approx(0.5)        # 2 s / 4: kf_max_interval_s
    assert sw.min_interval_s(2, 1.0) == pytest.approx(7.0 / 28)
    assert sw.min_interval_s(30, 7.9) == pytest.approx(0.1)        # full: what is left
    off = StartWindow(dict(wc, start_kf_spread=False))
    off.begin(0.0, moving=True)
    assert off.open and off.min_interval_s(10, 4.0) == 0.0
    sw.begin(0.0, moving=True)
    sw.size(8.5)                                        # the span ran out
    assert sw.min_interval_s(10, 8.5) == 0.0


def test_start_window_only_after_a_motion_start_and_ends_when_the_speed_is_pinned():
    wc = dict(CFG["window"], size=10, start_size=30, start_span_s=8.0, start_exit_rel_sigma=0.015,
              start_exit_min_speed_m_s=0.3)
    sw = StartWindow(wc)
    sw.begin(0.0, moving=False)
    assert sw.size(1.0) == 10 and not sw.open
    sw.begin(0.0, moving=True)
    assert sw.size(1.0) == 30
    v = np.array([2.0, 0.0, 0.0])
    sw.maybe_end(v, np.eye(3) * (0.05 ** 2), 2.0)       # sigma 2.5 % of the speed: stays
    assert sw.open
    sw.maybe_end(v, np.eye(3) * (0.02 ** 2), 2.5)       # 1 %: ends
    assert not sw.open and sw.lasted_s == 2.5 and sw.size(2.6) == 10
    sw.begin(0.0, moving=True)
    assert sw.size(8.5) == 10 and sw.lasted_s == 8.0    # the span ran out


def test_td_window_keeps_more_keyframes_while_td_is_poorly_known_with_hysteresis():
    """td estimated online with a sigma above td_window_sigma_ms: td_size keyframes (or the
    start window's, if larger); off once the sigma is below TD_WINDOW_EXIT x that, not before;
    a held td changes nothing; fixed td (not online), td_size 0 or kept landmarks: never."""
    wc = dict(CFG["window"], td_size=12, td_window_sigma_ms=0.1, kept_landmarks=0)
    tw = TdWindow(wc, online=True)
    assert tw.size(10) == 12 and tw.size(30) == 30          # before any solve: td unknown
    tw.update("estimating", 0.5e-3)
    assert tw.size(10) == 12
    tw.update("estimating", 0.5 * (1 + TD_WINDOW_EXIT) * 0.1e-3)   # between exit and entry
    assert tw.size(10) == 12
    tw.update("estimating", 0.9 * TD_WINDOW_EXIT * 0.1e-3)
    assert tw.size(10) == 10
    tw.update("estimating", 0.09e-3)                        # below entry: stays off
    tw.update("held", 5e-3)                                 # held: unchanged
    assert tw.size(10) == 10
    tw.update("estimating", 0.2e-3)                         # td re-opened (a clock step)
    assert tw.size(10) == 12
    tw.update("held", 1e-6)
    assert tw.size(10) == 12
    for off in (TdWindow(wc, online=False), TdWindow(dict(wc, td_size=0), online=True),
                TdWindow(dict(wc, kept_landmarks=40), online=True)):    # sparse tracks
        off.update("estimating", 1e-3)
        assert off.size(10) == 10


def test_park_anchor_is_one_keyframe_for_the_whole_park():
    """Every static keyframe of a park is held to ONE keyframe's pose variable (a relative
    factor, not a prior on its value); a new park takes a new anchor; an anchor that left the
    window hands over to the oldest static keyframe still in it."""
    st = Stillness(CFG["static"])
    f1 = st.factors(1, 0, True, {0}, [])
    f2 = st.factors(2, 1, True, {0, 1}, [1])                  # still keyframe 0
    assert [t for _, _, t in f1] == ["zupt", "still"]
    for f, k in ((f1, 1), (f2, 2)):
        fac, kids, _ = f[1]
        assert isinstance(fac, gtsam.BetweenFactorPose3) and kids == {0, k}
        assert list(fac.keys()) == [X(0), X(k)] and fac.measured().equals(gtsam.Pose3(), 1e-12)
    # the factor measures relative motion only: the same error wherever the pair is
    p = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 2.0, 0.5]))
    d = gtsam.Pose3(gtsam.Rot3.Rx(1e-3), np.array([0.002, 0.0, 0.0]))
    errs = []
    for base in (gtsam.Pose3(), p):
        v = gtsam.Values()
        v.insert(X(0), base)
        v.insert(X(2), base.compose(d))
        errs.append(f2[1][0].error(v))
    assert errs[0] > 0 and abs(errs[0] - errs[1]) < 1e-9 * errs[0]
    assert st.factors(3, 2, True, {1, 2}, [1, 2])[1][1] == {1, 3}   # 0 left: the oldest static
    assert st.factors(4, 3, False, {1, 2, 3}, [1, 2, 3]) == [] and st.anchor is None
    assert st.factors(5, 4, True, {3, 4}, [3])[1][1] == {4, 5}       # a new park, a new anchor


def test_park_position_is_held_but_not_its_rotation():
    """The park's position is held to its value when the park began (a gauge direction:
    with relative factors alone a parked group slid 8.8 cm), its rotation is left to the
    data: tilting a parked keyframe costs (almost) nothing, moving it costs."""
    st = Stillness(CFG["static"])
    start = gtsam.Pose3(gtsam.Rot3.Rz(0.7), np.array([3.0, -1.0, 0.2]))
    f = st.factors(8, 7, True, {7}, [], start)
    assert [t for _, _, t in f] == ["zupt", "still", "still_position"] and f[2][1] == {8}
    hold = f[2][0]

    def cost(pose):
        v = gtsam.Values()
        v.insert(X(8), pose)
        return hold.error(v)
    tilted = gtsam.Pose3(start.rotation().compose(gtsam.Rot3.Rx(0.01)), start.translation())
    moved = gtsam.Pose3(start.rotation(), start.translation() + np.array([0.0, 0.002, 0.0]))
    s = CFG["static"]["still_pose_sigma_m"]
    assert cost(tilted) < 1e-9
    assert abs(cost(moved) - 0.5 * (0.002 / s) ** 2) < 1e-6 * cost(moved)
    assert st.factors(9, 8, True, {7, 8}, [8], moved)[2][0].prior().equals(start, 1e-12)  # one start


def test_factor_set_selection_for_marginalisation():
    fs = FactorSet()
    for kids, tag in (({0, 1}, "imu"), ({1, 2}, "imu"), ({0}, "init"), (set(), "theta_prior")):
        fs.add(object(), kids, tag)
    sel = fs.marginal_selection(0)
    assert sel == [True, False, True, True]
    fs.remove(sel)
    assert [(k, t) for _, k, t in fs.items] == [({1, 2}, "imu")]
    fs.drop_touching(2)
    assert fs.items == []


def test_two_ray_triangulation_and_depth_gate():
    lm = Landmarks(CFG["vision"])
    P = np.array([0.3, -0.2, 4.0])
    # three cameras along x, looking along z (world = camera axes)
    centres = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0]])
    Rwc = np.repeat(np.eye(3)[None], 3, 0)
    win = []
    for i, c in enumerate(centres):
        q = P - c
        win.append(_kf(i, 0.1 * i, [7], [q[:2] / q[2]]))
        lm.attach(win[-1])
    assert lm.state[win[0].chunk[0]] == PENDING

    class Cnt:
        chunks_rejected_depth = 0
        obs_rejected_triangulation = 0
    lm.triangulate_pending(win, Rwc, centres, sigma_n=1.0 / 400, residual_scale=1.0, counters=Cnt)
    c = win[0].chunk[0]
    assert lm.state[c] == ACTIVE
    np.testing.assert_allclose(lm.P[c], P, atol=1e-9)
    # parallel rays (a point at infinity seen by a translating camera) cannot be triangulated
    lm2 = Landmarks(CFG["vision"])
    win2 = [_kf(i, 0.1 * i, [7], [[0.0, 0.0]]) for i in range(3)]
    for kf in win2:
        lm2.attach(kf)
    lm2.triangulate_pending(win2, Rwc, centres, sigma_n=1.0 / 400,
                            residual_scale=1.0, counters=Cnt)
    assert lm2.state[win2[0].chunk[0]] == PENDING       # parallel rays: no parallax, stays pending


def test_a_bad_match_costs_a_new_point_that_observation_not_the_point():
    """A chunk whose triangulation does not fit its rays (bad matches, 30 px off) loses its
    worst observation - a bad one - and is triangulated again at once from the rest, one
    observation a round (two bad ones: two rounds, in the same call); a chunk of only 3
    observations keeps them (and stays pending)."""
    P = np.array([0.3, -0.2, 4.0])
    n = 7
    centres = np.column_stack([0.2 * np.arange(n), np.zeros(n), np.zeros(n)])
    Rwc = np.repeat(np.eye(3)[None], n, 0)

    class Cnt:
        chunks_rejected_depth = 0
        obs_rejected_triangulation = 0

    for n_obs, bad_at in ((6, (2,)), (7, (2, 5)), (3, (1,))):
        lm = Landmarks(CFG["vision"])
        win = []
        for i, c in enumerate(centres[:n_obs]):
            q = P - c
            xy = q[:2] / q[2] + (np.array([30.0, -10.0]) / 400 if i in bad_at else 0.0)
            win.append(_kf(i, 0.1 * i, [7], [xy]))
            lm.attach(win[-1])
        c = win[0].chunk[0]
        Cnt.obs_rejected_triangulation = 0
        lm.triangulate_pending(win, Rwc[:n_obs], centres[:n_obs], sigma_n=1.0 / 400, residual_scale=1.0,
                               counters=Cnt)
        if n_obs == 3:
            assert lm.state[c] == PENDING                # spoilt, and too short to lose one
            assert Cnt.obs_rejected_triangulation == 0 and all(kf.chunk[0] == c for kf in win)
            continue
        assert Cnt.obs_rejected_triangulation == len(bad_at)
        assert [int(kf.chunk[0] == c) for kf in win] == [int(i not in bad_at) for i in range(n_obs)]
        assert lm.state[c] == ACTIVE                      # from the rest, in the same call
        np.testing.assert_allclose(lm.P[c], P, atol=1e-9)


def test_newest_marginals_are_blocks_of_the_dense_inverse_of_the_free_variables():
    from vio.estimator.solver import newest_marginals
    nW, n_theta = 3, 2
    th0 = 15 * nW
    N = th0 + n_theta + 6                                   # with the extrinsic
    H = _spd(N, 9)
    free = np.ones(N, bool)
    free[th0 + 1] = False                                   # one time parameter held
    fi = np.nonzero(free)[0]
    C = np.zeros((N, N))
    C[np.ix_(fi, fi)] = np.linalg.inv(H[np.ix_(fi, fi)])
    m = newest_marginals(H, free, th0, n_theta, True, with_theta=False, with_velocity=True)
    np.testing.assert_allclose(m["pose"], C[th0 - 15:th0 - 9, th0 - 15:th0 - 9], rtol=1e-8)
    np.testing.assert_allclose(m["vel"], C[th0 - 9:th0 - 6, th0 - 9:th0 - 6], rtol=1e-8)
    np.testing.assert_allclose(m["ext"], C[th0 + 2:, th0 + 2:], rtol=1e-8)
    np.testing.assert_allclose(m["state"], C[th0 - 15:th0, th0 - 15:th0], rtol=1e-8)
    assert m["theta"] is None
    # a bias row held: no joint state block; the pose and velocity blocks stay right
    f2 = free.copy()
    f2[th0 - 2] = False
    fi2 = np.nonzero(f2)[0]
    C2 = np.zeros((N, N))
    C2[np.ix_(fi2, fi2)] = np.linalg.inv(H[np.ix_(fi2, fi2)])
    m2 = newest_marginals(H, f2, th0, n_theta, True, with_theta=False, with_velocity=True)
    assert m2["state"] is None
    np.testing.assert_allclose(m2["pose"], C2[th0 - 15:th0 - 9, th0 - 15:th0 - 9], rtol=1e-8)
    np.testing.assert_allclose(m2["vel"], C2[th0 - 9:th0 - 6, th0 - 9:th0 - 6], rtol=1e-8)
    np.testing.assert_allclose(m2["ext"], C2[th0 + 2:, th0 + 2:], rtol=1e-8)
    free[th0 + 1] = True
    m = newest_marginals(H, free, th0, n_theta, False, with_theta=True, with_velocity=False)
    np.testing.assert_allclose(m["theta"], np.linalg.inv(H)[th0:th0 + 2, th0:th0 + 2], rtol=1e-8)
    assert m["ext"] is None and m["vel"] is None


def test_presolve_rejects_near_points_and_gross_mismatches_of_their_own_frame():
    from vio.estimator.vision import VisionTerm
    vt = VisionTerm(CFG["vision"], 400.0, ["td"], False)
    w = np.repeat([0, 1], 50)
    e2 = np.ones(100)
    e2[3] = 4.0 * CFG["vision"]["chi2_gate"] * 1.1         # gross in a quiet frame
    e2[50:] = 400.0                                        # a frame whose residuals all grew (a step)
    depth = np.full(100, 5.0)
    depth[7] = 0.05                                        # at the camera plane
    bad, near = vt.presolve_rejects({"w": w}, e2, depth)
    assert set(np.nonzero(bad)[0]) == {3, 7} and set(np.nonzero(near)[0]) == {7}


def _vision_window(seed=3, nW=5, nL=40, ext=False):
    """A small window for the vision term: nW body poses along x, nL points 3-8 m ahead,
    every point seen by every frame (noisy, some Huber-weighted), image velocities."""
    from vio.estimator.vision import VisionTerm
    rng = np.random.default_rng(seed)
    Rs = np.array([gtsam.Rot3.Rz(0.05 * s).matrix() for s in range(nW)])
    ps = np.column_stack([0.3 * np.arange(nW), 0.02 * rng.normal(size=nW), np.zeros(nW)])
    P = np.column_stack([rng.uniform(-2, 2, nL), rng.uniform(-2, 2, nL), rng.uniform(3, 8, nL)])
    Tbc = gtsam.Pose3(gtsam.Rot3.Ry(0.1), np.array([0.05, 0.0, 0.02]))
    w = np.repeat(np.arange(nW), nL)
    lm = np.tile(np.arange(nL), nW)
    Rwc = Rs[w] @ Tbc.rotation().matrix()
    pwc = ps[w] + Rs[w] @ Tbc.translation()
    Pc = np.einsum("nji,nj->ni", Rwc, P[lm] - pwc)
    z = Pc[:, :2] / Pc[:, 2:3] + rng.normal(scale=3.0 / 400, size=(w.size, 2))
    ob = dict(w=w, lm=lm, z=z, v=rng.normal(scale=0.5, size=(w.size, 2)), coeff=np.ones((w.size, 1)),
              s_lin=np.full(w.size, 0.001))
    vt = VisionTerm(CFG["vision"], 400.0, ["td"], ext)
    return vt, ob, Rs, ps, Tbc, P


@pytest.mark.parametrize("ext", [False, True])
def test_split_column_from_stored_rows_equals_a_linearisation_with_its_own_offset(ext):
    """The clock-step test's vision (with_split_column: the newest slots' own td change, from
    the rows stored by linearise, a subset of the observations) is the vision linearised
    afresh with an extra time parameter on those slots' observations, over that subset."""
    from vio.estimator.vision import VisionTerm
    vt, ob, Rs, ps, Tbc, P = _vision_window(ext=ext)
    theta = np.array([0.004])
    ng = 1 + (6 if ext else 0)
    _, vis = vt.linearise(ob, Rs, ps, Tbc, theta, P, ng)
    keep = np.random.default_rng(1).random(ob["w"].size) > 0.2
    newest = np.zeros(Rs.shape[0], bool)
    newest[-2:] = True
    got = VisionTerm.with_split_column(vis, keep, newest, 1)
    uniq, lm = np.unique(ob["lm"][keep], return_inverse=True)
    ob2 = {k: ob[k][keep] for k in ("w", "z", "v", "s_lin")}
    ob2["lm"] = lm
    ob2["coeff"] = np.column_stack([ob["coeff"][keep], newest[ob2["w"]].astype(float)])
    _, ref = vt.linearise(ob2, Rs, ps, Tbc, np.r_[theta, 0.0], P[uniq], ng + 1)
    for k in ("Hll", "gl", "Bt", "Hxx", "gx"):
        assert got[k].shape == ref[k].shape
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-12, atol=1e-12 * np.abs(ref[k]).max())


@pytest.mark.parametrize("ext", [False, True])
@pytest.mark.parametrize("drop", [0.0, 0.2])
def test_clock_step_system_from_the_stored_schur_complement_equals_eliminating_afresh(ext, drop):
    """The clock-step test's reduced vision (split_column_eliminated: from the Schur
    complement the linearisation formed, plus the extra column's row, with the landmarks
    that lost rows to the frame gate swapped) equals eliminating the landmarks of
    with_split_column's blocks afresh; without a stored complement it is that."""
    from vio.estimator.vision import VisionTerm
    vt, ob, Rs, ps, Tbc, P = _vision_window(ext=ext)
    ng = 1 + (6 if ext else 0)
    _, vis = vt.linearise(ob, Rs, ps, Tbc, np.array([0.004]), P, ng)
    keep = np.random.default_rng(2).random(ob["w"].size) >= drop
    keep[ob["lm"] == 5] = False                 # a landmark without a row left
    if drop == 0.0:
        keep[:] = True
    newest = np.zeros(Rs.shape[0], bool)
    newest[-2:] = True
    Hr, gr, _ = VisionTerm.eliminate_landmarks(VisionTerm.with_split_column(vis, keep, newest, 1))
    direct = VisionTerm.split_column_eliminated(vis, keep, newest, 1)       # no complement stored
    Hv, gv, Hinv, C_ = VisionTerm.eliminate_landmarks(vis, want_c=True)
    vis["schur"] = (Hv, gv, C_, Hinv)
    Hs, gs = VisionTerm.split_column_eliminated(vis, keep, newest, 1)
    scale = np.abs(Hr).max()
    for H, g in (direct, (Hs, gs)):
        assert H.shape == Hr.shape == (6 * Rs.shape[0] + ng + 1,) * 2
        np.testing.assert_allclose(H, Hr, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(g, gr, rtol=0, atol=1e-9 * np.abs(gr).max())
    d = 6 * Rs.shape[0] + 1                     # the extra column's row is not zero
    assert np.abs(Hs[d]).max() > 1e-3 * scale


def test_frame_gates_are_each_frames_median_scaled_gate():
    """The chi-square gate of every observation is chi2_gate x max(1, its frame's median
    whitened error / 1.386) (1 for a frame with a NaN error), frames in any order."""
    from vio.estimator.vision import CHI2_2DOF_MEDIAN, VisionTerm
    vt = VisionTerm(CFG["vision"], 400.0, ["td"], False)
    rng = np.random.default_rng(4)
    w = rng.integers(0, 6, 301)                       # unsorted, uneven frames (one may be empty)
    e2 = rng.chisquare(2, w.size) * np.where(w == 2, 9.0, 1.0)
    e2[np.nonzero(w == 4)[0][:1]] = np.nan
    got = vt.frame_gates({"w": w}, e2)
    k = CFG["vision"]["chi2_gate"]
    for f in np.unique(w):
        m = w == f
        med = np.median(e2[m])
        want = k if np.isnan(med) else k * max(1.0, med / CHI2_2DOF_MEDIAN)
        np.testing.assert_allclose(got[m], want, rtol=1e-12)
    assert got[w == 2].min() > 3 * k                  # the noisy frame's gate widened
    assert vt.frame_gates({"w": np.zeros(0, int)}, np.zeros(0)).shape == (0,)
    # in frame order (as build gives them: the compiled path) the same gates, bit for bit
    order = np.argsort(w, kind="stable")
    got_sorted = vt.frame_gates({"w": w[order]}, e2[order])
    np.testing.assert_array_equal(got_sorted, got[order])


def test_a_dropped_frame_is_bent_by_its_time_fraction_of_how_the_next_frame_moved():
    from vio.estimator.keyframes import bend_dropped
    Pb = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([1.0, 0.0, 0.0]))
    Pc_then = gtsam.Pose3(gtsam.Rot3.Rz(0.2), np.array([2.0, 0.0, 0.0]))
    Pc_now = gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([2.2, 0.4, 0.0]))
    assert bend_dropped(Pb, Pc_then, Pc_now, 0.0).equals(Pb, 1e-12)        # at its keyframe
    assert bend_dropped(Pc_then, Pc_then, Pc_now, 1.0).equals(Pc_now, 1e-12)  # at c: c now
    half = bend_dropped(Pb, Pc_then, Pc_now, 0.5)
    np.testing.assert_allclose(half.translation(), [1.1, 0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(gtsam.Rot3.Logmap(half.rotation()), [0, 0, 0.15], atol=1e-12)
