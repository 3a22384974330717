"""The re-cut (VINS-Mono's coarse-to-fine compensation): when td moved by more than
td.recut_threshold_ms since a keyframe's interval was cut, every state moves to its new
instant along its own motion and the IMU factors are re-cut there, so tens of milliseconds
are handled, not only small shifts.

Owns nothing: it moves the window's states (values), the prior's linearisation points and
the IMU factors that the core passes in, and nothing else."""
from __future__ import annotations

import numpy as np
from gtsam.symbol_shorthand import B, V, X

from .imu_term import shift_along_motion


def recut_window(window, values, prior, factors, imu_term, theta, threshold) -> bool:
    """Re-cut when a keyframe's shift coeff.theta moved by more than threshold from the one
    its interval was cut at (s_lin); returns whether it did. The prior's linearisation point
    moves by exactly the state's shift, so the prior's dx is unchanged (with the 1/2 a d^2
    term: without it a 50 ms re-cut at 5 m/s^2 leaves a fake 6 mm prior residual)."""
    moved = [abs(float(kf.coeff @ theta) - kf.s_lin) for kf in window]
    if max(moved) <= threshold:
        return False
    for kf in window:
        s_new = float(kf.coeff @ theta)
        d = s_new - kf.s_lin
        if d == 0.0:
            continue
        pose = values.atPose3(X(kf.id))
        vel = np.asarray(values.atVector(V(kf.id)))
        bias = values.atConstantBias(B(kf.id))
        w_b, acc_w = imu_term.motion_at(pose, imu_term.body_rates(kf.t_state, bias))
        new_pose, new_vel = shift_along_motion(pose, vel, w_b, acc_w, d)
        values.update(X(kf.id), new_pose)
        values.update(V(kf.id), new_vel)
        if prior is not None and X(kf.id) in prior.keys:
            lp = prior.lin.atPose3(X(kf.id))
            prior.lin.update(X(kf.id), shift_along_motion(lp, vel, w_b, acc_w, d)[0])
            prior.lin.update(V(kf.id), np.asarray(prior.lin.atVector(V(kf.id))) + acc_w * d)
        kf.s_lin = s_new
    # rebuild the IMU factors between window keyframes
    ids = {kf.id: kf for kf in window}
    factors.replace_tagged("imu", lambda f, kids: imu_term.factor(values, *(ids[k] for k in sorted(kids)))[0])
    return True
