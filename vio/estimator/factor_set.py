"""The GTSAM factors of the window (IMU, priors, zero-velocity, park anchor), each with the
keyframes it touches and a tag, and their normal equations (linearised in C++).

Owns: the list of factors. Must not touch: values (passed in), the prior, the vision term."""
from __future__ import annotations

import numpy as np

from .window import rows


class FactorSet:
    def __init__(self):
        self.items: list = []      # (gtsam factor, set of keyframe ids, tag)

    def add(self, f, kf_ids: set, tag: str):
        self.items.append((f, set(kf_ids), tag))

    def drop_touching(self, kf_id: int):
        """Remove every factor on keyframe kf_id (a frame dropped as no keyframe)."""
        self.items = [(f, k, t) for f, k, t in self.items if kf_id not in k]

    def marginal_selection(self, kf_id: int) -> list:
        """Which factors enter the marginalisation of keyframe kf_id: those on it and the
        global ones (on no keyframe: the time-parameter and extrinsic priors)."""
        return [(kf_id in kids) or (len(kids) == 0) for _, kids, _ in self.items]

    def remove(self, sel: list):
        self.items = [f for f, s in zip(self.items, sel) if not s]

    def replace_tagged(self, tag: str, make):
        """Rebuild every factor with this tag: make(factor, keyframe ids) -> new factor."""
        self.items = [(make(f, kids) if t == tag else f, kids, t) for f, kids, t in self.items]

    def system(self, values, off, N, sel=None, split_tag=None):
        """Normal equations (H, g, cost) of the factors (sel: a mask) in the layout off. With
        split_tag, the Hessian of the factors with that tag is also returned on its own."""
        H = np.zeros((N, N))
        g = np.zeros(N)
        Hs = np.zeros((N, N)) if split_tag else None
        cost = 0.0
        for i, (f, _, tag) in enumerate(self.items):
            if sel is not None and not sel[i]:
                continue
            jf = f.linearize(values)
            A, b = jf.jacobian()
            idx = rows(off, list(jf.keys()))
            AtA = A.T @ A
            H[np.ix_(idx, idx)] += AtA
            if split_tag and tag == split_tag:
                Hs[np.ix_(idx, idx)] += AtA
            g[idx] += A.T @ b
            cost += 0.5 * float(b @ b)
        if split_tag:
            return H, g, cost, Hs
        return H, g, cost

    def cost(self, values) -> float:
        return sum(float(f.error(values)) for f, _, _ in self.items)
