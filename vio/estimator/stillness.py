"""Stillness: the constraints of a frame detected static (the detection itself is the
pipeline's, vio.pipeline, from IMU and image motion).

Owns: the park anchor, the one keyframe a parked platform is held to. Must not touch: values,
the window (the core adds the factors returned)."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X


# [rad] rotation sigma of the park's position hold: no information on rotation
STILL_ROTATION_FREE_SIGMA = 1e3


class Stillness:
    def __init__(self, cfg_static: dict):
        self.sc = cfg_static
        self.anchor = None           # id of the keyframe a parked platform is held to
        self.anchor_p = None         # its pose when the park began (a constant; only its position is held)

    def factors(self, kf_id: int, prev_id: int, static: bool, window_ids, static_ids,
                prev_pose: gtsam.Pose3 | None = None) -> list:
        """(factor, keyframe ids, tag) for keyframe kf_id: a zero velocity and "no motion
        since the anchor" when static. The anchor is the pose VARIABLE of one keyframe, the
        one before the park began (prev_id then): chaining frame-to-frame "no motion"
        factors lets the whole window creep (measured: 0.2-0.7 m over a 20 s park after an
        imperfect drive), one anchor not. A relative factor, not a prior on the anchor's
        value: that value is an estimate, and N static keyframes each held to it as a
        constant claimed its tilt to 1 mrad / sqrt(N) (0.5 mrad after a 1 s still start,
        where an accelerometer bias of 0.02 m/s^2 leaves it uncertain to ~2 mrad; the pose
        NEES of a 2 m/s figure-8 was 6.5 instead of 3). When the anchor has left the window
        (window_ids: the window's other keyframes; marginalised, its relations are in the
        prior), the oldest static keyframe in the window (static_ids, oldest first; else
        prev_id) takes over."""
        if not static:
            self.anchor = None
            self.anchor_p = None
            return []
        sc = self.sc
        if self.anchor is None:
            self.anchor = prev_id
            self.anchor_p = prev_pose
        elif self.anchor not in window_ids:
            self.anchor = next(iter(static_ids), prev_id)
        return [(gtsam.PriorFactorVector(V(kf_id), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sc["zupt_sigma_m_s"])),
                 {kf_id}, "zupt"),
                (gtsam.BetweenFactorPose3(X(self.anchor), X(kf_id), gtsam.Pose3(),
                                          gtsam.noiseModel.Isotropic.Sigma(6, sc["still_pose_sigma_m"])),
                 {self.anchor, kf_id}, "still")] + self._position_hold(kf_id)

    def _position_hold(self, kf_id: int) -> list:
        """The park's position held to its value at the park's start, a constant (the
        rotation free: its roll and pitch are observable and must come from the data).
        Why: with relative factors alone the whole parked group (anchor, parked keyframes
        and their landmarks) can slide along the unobservable translation, and did: 8.8 cm
        over a 20 s park after a 3.4 m/s drive. Position is a gauge direction: holding it
        claims nothing about tilt, scale or td."""
        if self.anchor_p is None:
            return []
        s = self.sc["still_pose_sigma_m"]
        sig = np.r_[[STILL_ROTATION_FREE_SIGMA] * 3, [s] * 3]
        # the mean's rotation is the anchor's, so the error's translation part is the
        # displacement in the anchor's frame (Pose3 Logmap), isotropic: any rotation would do
        return [(gtsam.PriorFactorPose3(X(kf_id), self.anchor_p, gtsam.noiseModel.Diagonal.Sigmas(sig)),
                 {kf_id}, "still_position")]
