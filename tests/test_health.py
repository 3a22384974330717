"""vio.health against analytic cases: each failure check fires on its own and not below its
limit; the re-anchoring transform puts a new initialisation's start pose on the target; the
propagation falls back to the mean velocity when the IMU's velocity misses the new one."""
from __future__ import annotations

import vio  # noqa: F401
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio import health
from vio.configs.loader import load_config
from vio.factors.imu import ImuBuffer, make_params
from vio.datasets.types import ImuCalib

FC = load_config(None)["failure"]


def _state(t=0.0, p=(0, 0, 0), v=(1, 0, 0), ba=(0, 0, 0), bg=(0, 0, 0), td=0.0, yaw_deg=0.0):
    R = gtsam.Rot3(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix())
    return health.GoodState(t, gtsam.Pose3(R, np.asarray(p, float)), np.asarray(v, float),
                            gtsam.imuBias.ConstantBias(np.asarray(ba, float), np.asarray(bg, float)), td)


def test_a_sane_state_passes():
    assert health.failure_reason(_state(0.05, p=(0.05, 0, 0)), _state(), 0.0, FC) is None


@pytest.mark.parametrize("kw,word", [
    (dict(ba=(0, 0, FC["max_accel_bias_m_s2"] * 1.01)), "accelerometer bias"),
    (dict(bg=(FC["max_gyro_bias_rad_s"] * 1.01, 0, 0)), "gyro bias"),
    (dict(v=(0, FC["max_speed_m_s"] * 1.01, 0)), "speed"),
    (dict(p=(FC["max_jump_m"] * 1.01, 0, 0)), "jumped"),
    (dict(yaw_deg=FC["max_rotation_jump_deg"] * 1.01), "attitude jumped"),
    (dict(td=FC["max_td_change_ms"] * 1.01e-3), "td moved"),
])
def test_each_check_fires_just_above_its_limit(kw, word):
    why = health.failure_reason(_state(0.05, **kw), _state(), 0.0, FC)
    assert why is not None and word in why, why
    below = {k: tuple(0.98 * np.asarray(v)) if isinstance(v, tuple) else 0.98 * v for k, v in kw.items()}
    assert health.failure_reason(_state(0.05, **below), _state(), 0.0, FC) is None


@pytest.mark.parametrize("kw,word", [
    (dict(v=(np.nan, 0, 0)), "velocity"), (dict(p=(0, np.inf, 0)), "pose"),
    (dict(ba=(0, 0, np.nan)), "bias"), (dict(td=np.nan), "td")])
def test_a_nan_estimate_is_a_failure(kw, word):
    # every limit is a ">" comparison, which a NaN never passes: a NaN state was sane
    why = health.failure_reason(_state(0.05, **kw), _state(), 0.0, FC)
    assert why is not None and "not finite" in why and word in why, why


def test_vision_check_needs_consecutive_frames():
    n = int(FC["vision_frames"])
    assert health.failure_reason(_state(), None, 0.0, FC, vision_bad_frames=n - 1) is None
    assert "reprojection" in health.failure_reason(_state(), None, 0.0, FC, vision_bad_frames=n)


def test_anchor_transform_puts_the_new_start_on_the_target():
    rng = np.random.default_rng(0)
    R_new = Rotation.from_euler("ZYX", [40, 3, -2], degrees=True).as_matrix()
    p_new = rng.normal(size=3)
    R_t = Rotation.from_euler("ZYX", [-75, 3, -2], degrees=True).as_matrix()  # same tilt
    p_t = rng.normal(size=3) * 10
    target = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R_t), p_t), np.zeros(3))
    R_a, t_a = health.anchor_transform(R_new, p_new, target)
    np.testing.assert_allclose(R_a @ R_new, R_t, atol=1e-12)
    np.testing.assert_allclose(R_a @ p_new + t_a, p_t, atol=1e-12)
    np.testing.assert_allclose(R_a[2], [0, 0, 1], atol=1e-15)      # about the vertical only


def _imu(accel_x):
    t = np.arange(0.0, 2.0, 0.005)
    acc = np.column_stack([np.full_like(t, accel_x), np.zeros_like(t), np.full_like(t, 9.81)])
    calib = ImuCalib()
    return ImuBuffer(t, np.zeros((t.size, 3)), acc), make_params(calib)


def test_propagation_with_the_imu_and_its_fallback():
    # level, at rest, constant 1 m/s^2 forward: after 1 s v = 1 m/s, x = 0.5 m
    imu, params = _imu(1.0)
    good = _state(0.2, v=(0, 0, 0))
    st = health.propagate(good, imu, params, 1.2)
    np.testing.assert_allclose(st.velocity(), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(st.pose().translation(), [0.5, 0, 0], atol=1e-6)
    # the new initialisation says 3 m/s there: the IMU is not trusted for position
    c, how = health.carry(good, st, 1.2, np.array([3.0, 0, 0]), tol_m_s=1.0)
    assert how == "mean velocity"
    np.testing.assert_allclose(c.pose().translation(), [1.5, 0, 0], atol=1e-9)
    # ... and within the tolerance it is
    _, how = health.carry(good, st, 1.2, np.array([1.5, 0, 0]), tol_m_s=1.0)
    assert how == "imu"


def test_reanchor_puts_the_new_start_on_the_carried_state():
    imu, params = _imu(1.0)
    good = _state(0.2, p=(5, -2, 1), v=(0, 0, 0), yaw_deg=30.0)
    R_new = Rotation.from_euler("ZYX", [-100, 0, 0], degrees=True).as_matrix()
    R_a, t_a, how = health.reanchor(good, imu, params, 1.2, R_new, np.zeros(3),
                                    R_new @ np.array([1.0, 0, 0]), tol_m_s=0.5)
    st = health.propagate(good, imu, params, 1.2)
    assert how == "imu"
    np.testing.assert_allclose(R_a @ R_new, st.pose().rotation().matrix(), atol=1e-9)
    np.testing.assert_allclose(t_a, st.pose().translation(), atol=1e-9)


def test_saturated_runs_are_found_and_only_those():
    from vio.preprocess import _saturated
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (400, 3))
    x[100:130, 0] = 156.9            # clipped at +16 g
    x[300:302, 0] = 156.9            # two samples: not a run
    x[200:240, 2] = 5.0              # a constant, but not at a plausible full scale
    bad = _saturated(x, 2 * 9.81)
    assert bad[100:130].all() and bad.sum() == 30
