"""The one IMU preintegration (vio.factors.imu: pieces + integrate_pieces), used by the
estimator's factors (ImuBuffer) and by the initialiser (vio.init.preintegrate), against the
closed form of a spinning, accelerating body."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from vio.datasets.types import ImuData
from vio.factors.imu import ImuBuffer, pieces
from vio.init import make_preint_params, preintegrate

W, A = 2.0, 3.0          # [rad/s] about body z; [m/s^2] constant along body x


def _closed_form(T):
    """Body frame at t: R(t) = Exp(W t z); specific force f_b = (A, 0, 0): the preintegrated
    velocity change (no gravity term) is a/w (sin wT, 1 - cos wT, 0)."""
    return A / W * np.array([np.sin(W * T), 1 - np.cos(W * T), 0.0])


def _samples(rate=200.0, dur=1.0):
    t = np.arange(0, dur + 1e-9, 1 / rate)
    gyro = np.tile([0.0, 0.0, W], (t.size, 1))
    accel = np.tile([A, 0.0, 0.0], (t.size, 1))
    return t, gyro, accel


def _params():
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(0.0)
    for s in (p.setGyroscopeCovariance, p.setAccelerometerCovariance, p.setIntegrationCovariance,
              p.setBiasOmegaCovariance, p.setBiasAccCovariance):
        s(1e-8 * np.eye(3))
    return p


def test_second_order_against_the_closed_form_and_both_users_agree():
    t, gyro, accel = _samples()
    t0, t1 = 0.1234, 0.8766                 # ends between samples
    buf = ImuBuffer(t, gyro, accel)
    pim = buf.preintegrate(_params(), gtsam.imuBias.ConstantBias(), t0, t1)
    T = t1 - t0
    ref = _closed_form(T)
    dv = np.asarray(pim.deltaVij())
    # second order: the half-step pre-rotation leaves ~(w dt)^2 / 12 of the rotation's effect
    # (1e-5 relative); without it (the estimator before: a start-of-step rotation, lagging by
    # w dt / 2 = 5 mrad) the error was 1.0e-2 m/s here, 1000x this bound
    assert np.linalg.norm(dv - ref) < 2e-5 * np.linalg.norm(ref)
    np.testing.assert_allclose(np.asarray(pim.deltaRij().matrix()),
                               gtsam.Rot3.Rz(W * T).matrix(), atol=1e-12)
    # the initialiser's preintegration (nanosecond stamps, PreintegratedImuMeasurements) is
    # the same scheme: the same numbers
    t_ns = (1_000_000_000_000 + np.round(t * 1e9)).astype(np.int64)
    imu = ImuData(t_ns, gyro, accel)
    p2 = make_preint_params(0.0, 1e-4, 1e-4)
    pim2 = preintegrate(imu, int(t_ns[0] + round(t0 * 1e9)), int(t_ns[0] + round(t1 * 1e9)), p2, np.zeros(3))
    np.testing.assert_allclose(np.asarray(pim2.deltaVij()), dv, atol=1e-9)
    np.testing.assert_allclose(np.asarray(pim2.deltaPij()), np.asarray(pim.deltaPij()), atol=1e-9)


def test_pieces_cut_at_the_ends_with_midpoint_values():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    g = np.column_stack([t * 10, np.zeros(4), np.zeros(4)])     # linear: 0, 1, 2, 3
    dt, gp, _ = pieces(t, g, g, 0.05, 0.25)
    np.testing.assert_allclose(dt, [0.05, 0.1, 0.05])
    np.testing.assert_allclose(gp[:, 0], [0.75, 1.5, 2.25])
    assert pieces(t, g, g, 0.2, 0.2)[0].size == 0


def test_bias_is_removed_before_the_pre_rotation():
    # a gyro bias b: the body turns at W, the gyro reads W + b; with bias b given, the result
    # is the unbiased closed form (to the same order)
    t, gyro, accel = _samples()
    b = np.array([0.0, 0.0, 0.3])
    ba = np.array([0.2, -0.1, 0.0])
    buf = ImuBuffer(t, gyro + b, accel + ba)
    pim = buf.preintegrate(_params(), gtsam.imuBias.ConstantBias(ba, b), 0.1, 0.9)
    ref = _closed_form(0.8)
    assert np.linalg.norm(np.asarray(pim.deltaVij()) - ref) == pytest.approx(0, abs=2e-5 * np.linalg.norm(ref))


def test_the_buffer_reuses_a_preintegration_only_for_the_same_params_bias_and_interval():
    """ImuBuffer.preintegrate keeps its last results: the same (params, bias, t0, t1) gives
    the same object; a different bias, interval or params object integrates again, and what
    it gives is what a buffer without the kept results gives."""
    t, gyro, accel = _samples()
    buf, fresh = ImuBuffer(t, gyro, accel), ImuBuffer(t, gyro, accel)
    p, p2 = _params(), _params()
    b0 = gtsam.imuBias.ConstantBias(np.zeros(3), np.zeros(3))
    b1 = gtsam.imuBias.ConstantBias(np.zeros(3), np.array([0.0, 0.0, 0.1]))
    first = buf.preintegrate(p, b0, 0.1, 0.6)
    assert buf.preintegrate(p, b0, 0.1, 0.6) is first
    for args in ((p, b1, 0.1, 0.6), (p, b0, 0.1, 0.7), (p2, b0, 0.1, 0.6)):
        got = buf.preintegrate(*args)
        assert got is not first
        want = fresh.preintegrate(*args)
        np.testing.assert_array_equal(got.deltaRij().matrix(), want.deltaRij().matrix())
        np.testing.assert_array_equal(got.deltaPij(), want.deltaPij())
        assert got.deltaTij() == want.deltaTij()
    # the gyro bias changes the rotation: the kept result for b0 was not handed out for b1
    assert not np.allclose(buf.preintegrate(p, b1, 0.1, 0.6).deltaRij().matrix(), first.deltaRij().matrix())


def test_pieces_values_equal_interpolation_over_the_whole_signal():
    """pieces() reads only the samples around [t0, t1]; its midpoint values must be those of
    np.interp over the whole record, bit for bit, also for intervals between two samples,
    before the first sample and after the last (clamped)."""
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.004, 0.006, 500))
    g, a = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    for t0, t1 in [(0.3, 1.1), (t[10] + 1e-4, t[10] + 2e-4), (t[0] - 0.05, t[3]), (t[-3], t[-1] + 0.05),
                   (t[-1] + 0.01, t[-1] + 0.02), (t[0] - 0.02, t[0] - 0.01), (t[5], t[9])]:
        dt, gp, ap = pieces(t, g, a, t0, t1)
        cuts = np.concatenate([[t0], t[(t > t0) & (t < t1)], [t1]])
        mid = 0.5 * (cuts[:-1] + cuts[1:])
        keep = np.diff(cuts) > 1e-9
        for k in range(3):
            assert np.array_equal(gp[:, k], np.interp(mid, t, g[:, k])[keep])
            assert np.array_equal(ap[:, k], np.interp(mid, t, a[:, k])[keep])


def test_a_preintegration_continued_from_a_checkpoint_equals_one_made_at_once(monkeypatch):
    """ImuBuffer.preintegrate continues the longest preintegration it has from the same
    (params, bias, t0) up to a sample before t1 (the frames of a keyframe interval ask for
    a -> b, a -> c, a -> d ...): the result is the one integrated from t0 (to roundoff: the
    pre-rotation is batched), for intervals ending between samples, on samples, before a kept
    end, across a duplicated stamp; and a growing interval integrates each sample once, not
    once per request."""
    import vio.factors.imu as fi
    rng = np.random.default_rng(2)
    n = 3000
    t = np.cumsum(rng.uniform(0.002, 0.003, n))
    t[700] = t[699]                                   # two samples with one stamp
    gyro, accel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0.0, 0.0, 9.8]
    p = _params()
    steps = []
    real = fi.integrate_pieces
    monkeypatch.setattr(fi, "integrate_pieces", lambda pim, dt, *a: steps.append(dt.size) or real(pim, dt, *a))
    buf = ImuBuffer(t, gyro, accel)
    for trial in range(30):
        bias = gtsam.imuBias.ConstantBias(rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.01)
        t0 = float(t[int(rng.integers(0, n - 400))]) if trial % 4 == 0 else float(rng.uniform(t[0], t[-400]))
        ends = t0 + np.concatenate([np.sort(rng.uniform(0.0, 0.8, 5)), rng.uniform(0.0, 0.8, 5)])
        ends[::3] = t[np.minimum(np.searchsorted(t, ends[::3]), n - 1)]       # on samples
        for t1 in ends.tolist():
            got = buf.preintegrate(p, bias, t0, t1)
            want = gtsam.PreintegratedCombinedMeasurements(p, bias)
            real(want, *pieces(t, gyro, accel, t0, t1), bias.gyroscope(), bias.accelerometer())
            assert got.deltaTij() == pytest.approx(want.deltaTij(), abs=1e-15)
            for f in ("deltaPij", "deltaVij", "preintMeasCov"):
                np.testing.assert_allclose(getattr(got, f)(), getattr(want, f)(), rtol=0, atol=1e-13)
            np.testing.assert_allclose(got.deltaRij().matrix(), want.deltaRij().matrix(), rtol=0, atol=1e-14)
    # a keyframe interval: a -> each of 40 frames 0.05 s apart at one bias
    steps.clear()
    b0 = gtsam.imuBias.ConstantBias()
    for k in range(1, 41):
        buf.preintegrate(p, b0, 1.0, 1.0 + 0.05 * k)
    inside = int(np.sum((t > 1.0) & (t < 3.0)))
    assert sum(steps) <= inside + 2 * 40, (sum(steps), inside)      # ~820, not ~16,000
