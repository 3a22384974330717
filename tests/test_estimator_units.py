"""Unit checks of the estimator's small pieces against analytic truth: the td random walk
on the dense prior (Woodbury), the batched 3x3 inverse and segment sums, IMU-burst
back-dating and frame re-stamping from the sensor counter."""
import gtsam
import numpy as np
from gtsam.symbol_shorthand import T, X

from vio import preprocess
from vio.configs.loader import load_config
from vio.estimator import Estimator, Prior
from vio.estimator.landmarks import Landmarks
from vio.estimator.linalg import inv3 as _inv3
from vio.estimator.solver import damped_step
from vio.estimator.vision import VisionTerm
from vio.datasets.types import CameraCalib, CameraFrames, ImuCalib, ImuData, Sequence


def test_prior_td_random_walk_adds_exactly_q_to_the_td_variance():
    rng = np.random.default_rng(0)
    n = 9
    A = rng.normal(size=(n, n))
    H = A @ A.T + np.eye(n)
    g = rng.normal(size=n)
    pr = Prior([X(1), T(0)], [6, 3], H.copy(), g.copy(), gtsam.Values())
    q = 2.5e-3
    pr.inflate_td(q)
    o = 6                                  # td is the first entry of T(0)
    C0 = np.linalg.inv(H)
    C1 = np.linalg.inv(pr.H)
    E = np.zeros((n, n)); E[o, o] = q
    np.testing.assert_allclose(C1, C0 + E, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.linalg.solve(pr.H, pr.g), np.linalg.solve(H, g), rtol=1e-9)


def test_inv3():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 3, 3))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    np.testing.assert_allclose(_inv3(S), np.linalg.inv(S), rtol=1e-8, atol=1e-10)


def _seq(imu_t, frame_t, counter=None):
    n = len(imu_t)
    return Sequence(root=None, imu=ImuData(np.asarray(imu_t, np.int64), np.zeros((n, 3)), np.zeros((n, 3))),
                    frames=CameraFrames(np.asarray(frame_t, np.int64), [None] * len(frame_t),
                                        counter=None if counter is None else np.asarray(counter, np.int64)),
                    cam=CameraCalib(np.eye(4), (752, 480), np.array([460.0, 460, 376, 240])),
                    imu_calib=ImuCalib(rate_hz=200.0))


def test_imu_bursts_backdated_by_index_at_the_nominal_rate():
    period = 5_000_000
    true = 10**18 + np.arange(96, dtype=np.int64) * period
    stamped = true.copy()
    for b in range(3):
        stamped[32 * b:32 * (b + 1)] = true[32 * b + 31]      # all stamped at arrival
    seq = _seq(stamped, [true[0]])
    rep = preprocess.backdate_imu_bursts(seq, load_config(None)["models"]["imu_batch_gap_ratio"])
    np.testing.assert_array_equal(seq.imu.t_ns, true)
    assert rep["bursts"] == 3 and rep["samples_backdated"] == 96


def test_frames_restamped_from_the_sensor_counter():
    period = 50_000_000
    counter = np.array([0, 1, 2, 4, 5, 6, 9, 10])           # frames 3, 7, 8 dropped
    n_local = np.arange(len(counter))
    written = 10**18 + n_local * period                        # driver's local counter
    seq = _seq(np.arange(10) * 10**8, written, counter)
    rep = preprocess.restamp_frames(seq, load_config(None)["models"]["frame_drops_gap_ratio"])
    np.testing.assert_array_equal(seq.frames.t_ns, 10**18 + counter * period)
    assert rep["dropped_frames"] == 3


def test_recut_moves_the_prior_linearisation_point_exactly_with_the_state():
    # A re-cut moves each keyframe state to its new instant along its own motion (rotation
    # by w d, position by v d + 1/2 a d^2, velocity by a d). The prior's linearisation point
    # must move by the same amount so that the prior's dx (and cost) is unchanged: before
    # the fix the 1/2 a d^2 term was missing (a 50 ms re-cut at 4 m/s^2 left 5 mm of fake
    # prior residual).
    from gtsam.symbol_shorthand import B, V
    from vio.estimator import Counters, Keyframe, StageTimes
    from vio.estimator.timemodel import TimeModel
    est = Estimator.__new__(Estimator)
    est.tm = TimeModel.__new__(TimeModel)
    est.tm.recut = 0.001
    est.counters, est.times = Counters(), StageTimes()
    from vio.estimator.factor_set import FactorSet
    est.factors = FactorSet()
    vals, lin = gtsam.Values(), gtsam.Values()
    est.window, est.sats = [], []
    rng = np.random.default_rng(3)
    keys, dims = [], []
    for i in range(3):
        kf = Keyframe(i, 0.1 * i, np.array([1.0]), 0.0, np.zeros(0, np.int64), np.zeros((0, 2)),
                      np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64))
        est.window.append(kf)
        P = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3), rng.normal(size=3))
        v = rng.normal(size=3) * 2.0
        vals.insert(X(i), P); vals.insert(V(i), v); vals.insert(B(i), gtsam.imuBias.ConstantBias())
        # the prior linearised a little away from the state
        Pl = P.retract(rng.normal(size=6) * 1e-3)
        lin.insert(X(i), Pl); lin.insert(V(i), v + rng.normal(size=3) * 1e-3)
        lin.insert(B(i), gtsam.imuBias.ConstantBias())
        keys += [X(i), V(i), B(i)]; dims += [6, 3, 6]
    td = 0.05                                              # td moved by 50 ms
    vals.insert(T(0), np.array([td])); lin.insert(T(0), np.array([td]))
    keys.append(T(0)); dims.append(1)
    est.values = vals
    n = sum(dims)
    A = rng.normal(size=(n, n))
    est.prior = Prior(keys, dims, A @ A.T + np.eye(n), rng.normal(size=n), lin)
    w_b, a_b = np.array([0.3, -0.2, 0.5]), np.array([1.0, 4.0, 9.0])
    from vio.estimator.imu_term import ImuTerm
    est.imu_term = ImuTerm.__new__(ImuTerm)
    est.imu_term.gravity = np.array([0.0, 0.0, -9.81])
    est.imu_term.body_rates = lambda t, bias: (w_b, a_b)
    dx0 = est.prior.dx(est.values)
    p_before = [est.values.atPose3(X(i)).translation().copy() for i in range(3)]
    est._maybe_recut()
    assert est.counters.recuts == 1
    assert all(abs(kf.s_lin - td) < 1e-15 for kf in est.window)
    # the states did move (by v d + 1/2 a d^2: several centimetres)...
    moved = [np.linalg.norm(est.values.atPose3(X(i)).translation() - p_before[i]) for i in range(3)]
    assert min(moved) > 0.01, moved
    # ...and the prior's dx did not, to second order: the right-multiplied rotation turns
    # the tangent space by |w| d = 0.03 rad, so a 1e-3 dx changes by ~3e-5 (the missing
    # 1/2 a d^2 was millimetres)
    np.testing.assert_allclose(est.prior.dx(est.values), dx0, atol=2e-4)


def test_chunk_table_compaction_keeps_every_referenced_chunk_and_resets_reused_slots():
    from vio.estimator import Keyframe
    est = Landmarks({})
    for c in range(5000):                       # 5000 chunks, all consumed ...
        est.new(c, 0, np.full(3, float(c)))
    est.state[:5000] = 0
    keep = [10, 4000, 4999]                     # ... but three still referenced
    est.state[4999] = 2
    kf = Keyframe(1, 0.0, np.ones(1), 0.0, np.array([7, 8, 9]), np.zeros((3, 2)), np.zeros((3, 2)),
                  np.zeros(3), np.array([10, -1, 4000]))
    est.track_chunk = {9: 4999}
    est.compact([kf])
    assert est.n == 3
    np.testing.assert_array_equal(kf.chunk, [0, -1, 1])          # order kept
    assert est.track_chunk == {9: 2}
    np.testing.assert_array_equal(est.P[:3, 0], keep)          # their data moved with them
    np.testing.assert_array_equal(est.track[:3], keep)
    assert est.state[2] == 2
    # a new chunk in a reused slot starts clean (no stale point from the dead chunk there)
    c = est.new(77, 1)
    assert c == 3 and not est.has_init[c] and not est.P[c].any() and est.state[c] == 1


def test_landmark_schur_complement_and_back_substitution_equal_the_dense_solve():
    # the window's Gauss-Newton step eliminates the landmarks (3x3 blocks) by a Schur
    # complement and back-substitutes them; at zero damping it must be the dense solution of
    # the full system [[Hxx, B], [B', blockdiag(Hll)]] [dx; dP] = [gx; gl]
    rng = np.random.default_rng(7)
    L, D = 40, 33
    # each residual row sees some pose dims and ONE landmark (as a reprojection does), so
    # the landmark-landmark blocks of J'J are zero off the diagonal
    J = np.zeros((400, D + 3 * L))
    for r in range(400):
        J[r, :D] = rng.normal(size=D) * (rng.random(D) < 0.2)
        lm = rng.integers(L)
        J[r, D + 3 * lm: D + 3 * lm + 3] = rng.normal(size=3)
    Hfull = J.T @ J + np.eye(D + 3 * L) * 0.5
    gfull = rng.normal(size=D + 3 * L)
    Hxx = Hfull[:D, :D]
    Bt = np.stack([Hfull[:D, D + 3 * l: D + 3 * l + 3] for l in range(L)], axis=2)   # (D,3,L)
    Hll = np.stack([Hfull[D + 3 * l: D + 3 * l + 3, D + 3 * l: D + 3 * l + 3] for l in range(L)])
    vis = {"Hxx": Hxx, "gx": gfull[:D], "Bt": Bt, "Hll": Hll, "gl": gfull[D:].reshape(L, 3)}
    Hr, gr, _ = VisionTerm.eliminate_landmarks(vis)
    dx, dP = damped_step(Hr, gr, vis, np.ones(D, bool), 0.0, np.arange(D), D)
    ref = np.linalg.solve(Hfull, gfull)
    np.testing.assert_allclose(dx, ref[:D], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(dP.ravel(), ref[D:], rtol=1e-6, atol=1e-8)


def test_a_snapshot_copy_of_frames_and_satellites_keeps_its_chunks():
    """Estimator.snapshot deep-copies the window's frames and the satellites: the copy's
    chunk ids (the one array changed in place later) are its own, the other arrays are shared
    (only ever replaced), and the satellite's frame is a copy too."""
    import copy
    from vio.estimator.satellites import Satellite
    from vio.estimator.window import Keyframe
    kf = Keyframe(3, 1.5, np.zeros(1), 0.0, np.arange(4), np.zeros((4, 2)), np.zeros((4, 2)),
                  np.zeros(4), np.array([0, 1, -1, 2]))
    st = Satellite(kf, 1, 4, None, None, np.array([0.0, 0.0, -9.81]), f=0.25, t=0.1)
    k2, s2 = copy.deepcopy(kf), copy.deepcopy(st)
    kf.chunk[0] = 7
    assert k2.chunk[0] == 0 and s2.kf.chunk[0] == 0
    assert k2.xy is kf.xy and s2.kf is not kf and s2.kf.track_ids is kf.track_ids
    assert (k2.id, k2.t_cam, s2.a, s2.c, s2.f, s2.t) == (3, 1.5, 1, 4, 0.25, 0.1)
    assert isinstance(k2, Keyframe) and isinstance(s2, Satellite) and k2.t_state == 1.5
