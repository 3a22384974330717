"""The GTSAM factors of the window (IMU, priors, zero-velocity, park anchor), each with the
keyframes it touches and a tag, and their normal equations (linearised in C++).

Owns: the list of factors. Must not touch: values (passed in), the prior, the vision term."""
from __future__ import annotations

import gtsam
import numpy as np

from .window import rows


class FactorSet:
    def __init__(self):
        self._items: list = []     # (gtsam factor, set of keyframe ids, tag)
        self._graphs: dict = {}    # the GTSAM graphs of system(), for the current items

    @property
    def items(self) -> list:
        return self._items

    @items.setter
    def items(self, items: list):
        self._items = items
        self._graphs = {}

    def add(self, f, kf_ids: set, tag: str):
        self._items.append((f, set(kf_ids), tag))
        self._graphs = {}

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

    def _graph(self, sel, tag=None, off=None):
        """(graph, its keys in layout order) of the factors sel (a mask or None), those with
        this tag only (or all), built once per set of items and layout."""
        ck = (None if sel is None else tuple(sel), tag, None if off is None else tuple(off))
        got = self._graphs.get(ck)
        if got is None:
            graph = gtsam.NonlinearFactorGraph()
            keys = set()
            for i, (f, _, t) in enumerate(self._items):
                if (sel is not None and not sel[i]) or (tag is not None and t != tag):
                    continue
                graph.push_back(f)
                keys.update(f.keys())
            keys = sorted(keys, key=lambda k: off[k][0]) if off is not None else sorted(keys)
            ordering = gtsam.Ordering()
            for k in keys:
                ordering.push_back(k)
            got = self._graphs[ck] = (graph, ordering, keys)
        return got

    def _dense(self, values, off, N, sel=None, tag=None, jac_at=None):
        graph, ordering, keys = self._graph(sel, tag, off)
        H = np.zeros((N, N))
        g = np.zeros(N)
        if not keys:
            return H, g, 0.0
        idx = rows(off, keys)
        if jac_at is not None:
            # first-estimate Jacobians: A at jac_at, the whitened residual b at values (two
            # C++ linearisations; GTSAM has no call for a Jacobian at one point and an error
            # at another)
            A, _ = graph.linearize(jac_at).jacobian(ordering)
            _, b = graph.linearize(values).jacobian(ordering)
            H[np.ix_(idx, idx)] = A.T @ A
            g[idx] = A.T @ b
            return H, g, 0.5 * float(b @ b)
        # one GTSAM call linearises the factors and forms [A b]'[A b] in C++ (a Python loop
        # over the factors' Jacobians was 1.1 ms per linearisation, 8 % of a run)
        Ab = graph.linearize(values).augmentedHessian(ordering)
        H[np.ix_(idx, idx)] = Ab[:-1, :-1]
        g[idx] = Ab[:-1, -1]
        return H, g, 0.5 * float(Ab[-1, -1])

    def system(self, values, off, N, sel=None, split_tag=None, jac_at=None):
        """Normal equations (H, g, cost) of the factors (sel: a mask) in the layout off, their
        Jacobians at jac_at when given (first-estimate Jacobians; residuals at values). With
        split_tag, the Hessian of the factors with that tag is also returned on its own."""
        H, g, cost = self._dense(values, off, N, sel, jac_at=jac_at)
        if split_tag:
            return H, g, cost, self._dense(values, off, N, sel, split_tag, jac_at=jac_at)[0]
        return H, g, cost

    def cost(self, values) -> float:
        return float(self._graph(None, None)[0].error(values)) if self._items else 0.0
