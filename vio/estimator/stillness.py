"""Stillness: the constraints of a frame detected static (the detection itself is the
pipeline's, vio.pipeline, from IMU and image motion).

Owns: the park anchor, the one pose a parked platform is held to. Must not touch: values,
the window (the core adds the factors returned)."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X


class Stillness:
    def __init__(self, cfg_static: dict):
        self.sc = cfg_static
        self.anchor = None           # pose held while the platform is detected static

    def factors(self, kf_id: int, prev_pose: gtsam.Pose3, static: bool) -> list:
        """(factor, tag) for keyframe kf_id: a zero velocity and the park anchor when static.
        A parked platform is anchored to ONE pose, the estimate when the park began:
        chaining frame-to-frame "no motion" factors still lets the whole window creep
        (measured: 0.2-0.7 m over a 20 s park after an imperfect drive), an anchor not."""
        if not static:
            self.anchor = None
            return []
        sc = self.sc
        if self.anchor is None:
            self.anchor = prev_pose
        return [(gtsam.PriorFactorVector(V(kf_id), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sc["zupt_sigma_m_s"])), "zupt"),
                (gtsam.PriorFactorPose3(X(kf_id), self.anchor, gtsam.noiseModel.Isotropic.Sigma(6, sc["still_pose_sigma_m"])), "still")]
