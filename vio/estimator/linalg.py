"""Small dense linear-algebra kernels of the estimator: batched 3x3 inverses (the landmark
blocks) and the Schur complement that eliminates a set of variables from normal equations.

Owns nothing; pure functions of arrays. numpy has no batched symmetric 3x3 inverse that is
fast on 10^4 tiny matrices (np.linalg.inv loops in LAPACK per matrix), hence inv3."""
from __future__ import annotations

import numpy as np


def inv3(A: np.ndarray) -> np.ndarray:
    """Batched inverse of symmetric 3x3 matrices by the adjugate (much faster than
    np.linalg.inv on many tiny matrices)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    co00 = d * f - e * e
    co01 = c * e - b * f
    co02 = b * e - c * d
    det = a * co00 + b * co01 + c * co02
    inv = np.empty_like(A)
    inv[:, 0, 0] = co00
    inv[:, 0, 1] = inv[:, 1, 0] = co01
    inv[:, 0, 2] = inv[:, 2, 0] = co02
    inv[:, 1, 1] = a * f - c * c
    inv[:, 1, 2] = inv[:, 2, 1] = b * c - a * e
    inv[:, 2, 2] = a * d - b * b
    return inv / det[:, None, None]


# Ridge on the eliminated block of a marginalisation: the oldest keyframe's 15 dims are
# always informed (IMU factor, prior), the ridge only guards a rank-deficient corner.
MARG_RIDGE = 1e-9


def schur_eliminate(H: np.ndarray, g: np.ndarray, m: np.ndarray, ridge: float = MARG_RIDGE):
    """Eliminate the variables m from the normal equations (H, g) of 0.5 dx'H dx - g'dx:
    returns (H', g', keep) over the other variables keep (in their order), H' symmetrised."""
    keep = np.setdiff1d(np.arange(H.shape[0]), m)
    Hmm = H[np.ix_(m, m)] + ridge * np.eye(m.size)
    Hkm = H[np.ix_(keep, m)]
    S = np.linalg.solve(Hmm, np.column_stack([Hkm.T, g[m]]))
    Hn = H[np.ix_(keep, keep)] - Hkm @ S[:, :-1]
    gn = g[keep] - Hkm @ S[:, -1]
    return 0.5 * (Hn + Hn.T), gn, keep
