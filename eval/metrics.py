"""Trajectory metrics on plain arrays: time association by interpolation, Umeyama alignment
(SE3, Sim3 and 4-DoF position+yaw), absolute trajectory error (ATE), relative pose error
(RPE) over sub-trajectory lengths, and the error-against-speed regression e = m*v + b.

This is the pure core (evo's ``evo/core`` pattern): numpy/scipy arrays in, numbers and arrays
out. It must not read or write files, plot, print, or import the estimator. Times are
seconds (float64), positions metres, quaternions (w, x, y, z) as in EuRoC and GroundTruth.

Why some of this is hand-written: evo (which the test suite uses as the reference these
numbers must agree with) is a test-only, GPL-3 dependency and does not interpolate with a
refusal to extrapolate, has no 4-DoF alignment and no error-vs-speed fit; the Umeyama SVD
below is the ten-line textbook algorithm (Umeyama 1991, eqs. 34-43), checked against evo in
tests/test_eval_evo.py. Slerp, rotation algebra and the linear regression are scipy's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation, Slerp

from vio.errors import VioError

ALIGNMENTS = ("se3", "4dof", "sim3")
# rpg_trajectory_evaluation's default sub-trajectory lengths are a percentage of the total
# length; a fixed metre list is used when the trajectory is long enough for it.
RPE_PRESET_M = (10.0, 20.0, 30.0, 40.0, 50.0)
RPE_PERCENT = (10.0, 20.0, 30.0, 40.0, 50.0)


# --------------------------------------------------------------------------- containers
@dataclass
class Poses:
    """A stamped trajectory: body (IMU) frame in the world frame."""
    t_s: np.ndarray                 # (N,) seconds, strictly increasing
    p: np.ndarray                   # (N,3) m
    q: np.ndarray                   # (N,4) w,x,y,z (unit)
    v: np.ndarray | None = None     # (N,3) m/s world velocity, when known (ground truth)

    def __post_init__(self):
        self.t_s = np.asarray(self.t_s, dtype=float).reshape(-1)
        self.p = np.asarray(self.p, dtype=float).reshape(-1, 3)
        self.q = np.asarray(self.q, dtype=float).reshape(-1, 4)
        n = self.t_s.shape[0]
        if self.p.shape[0] != n or self.q.shape[0] != n:
            raise VioError(f"trajectory arrays disagree in length: {n} stamps, "
                           f"{self.p.shape[0]} positions, {self.q.shape[0]} quaternions")
        if self.v is not None:
            self.v = np.asarray(self.v, dtype=float).reshape(-1, 3)
            if self.v.shape[0] != n:
                raise VioError(f"velocity array has {self.v.shape[0]} rows for {n} stamps")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def R(self) -> Rotation:
        return Rotation.from_quat(self.q, scalar_first=True)

    def subset(self, idx) -> "Poses":
        return Poses(self.t_s[idx], self.p[idx], self.q[idx], None if self.v is None else self.v[idx])


def poses_from_groundtruth(gt) -> Poses:
    """vio.datasets.types.GroundTruth (t_ns int64, p, q wxyz, v) -> Poses in seconds."""
    t_ns = np.asarray(gt.t_ns, dtype=np.int64)
    return Poses(t_ns.astype(np.float64) * 1e-9, gt.p, gt.q, getattr(gt, "v", None))


def path_length(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def accumulated_distance(p: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


# --------------------------------------------------------------------------- association
def _check_increasing(t: np.ndarray, what: str) -> None:
    if t.shape[0] < 2:
        raise VioError(f"{what} has {t.shape[0]} poses; at least 2 are needed")
    if not np.all(np.isfinite(t)):
        raise VioError(f"{what} has non-finite timestamps")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise VioError(f"{what} timestamps are not strictly increasing (first at pose {bad[0] + 1}: "
                       f"{t[bad[0]]:.9f} then {t[bad[0] + 1]:.9f} s)")


def interpolate_poses(ref: Poses, t_query: np.ndarray) -> Poses:
    """Ref sampled at t_query: positions (and velocities) linear, orientations slerp.
    Refuses (VioError) rather than extrapolate: every query must lie inside ref's span."""
    _check_increasing(ref.t_s, "ground truth")
    t_query = np.asarray(t_query, dtype=float).reshape(-1)
    outside = (t_query < ref.t_s[0]) | (t_query > ref.t_s[-1])
    if np.any(outside):
        raise VioError(f"{int(outside.sum())} requested stamps lie outside the ground-truth span "
                       f"[{ref.t_s[0]:.6f}, {ref.t_s[-1]:.6f}] s; refusing to extrapolate")
    p = np.column_stack([np.interp(t_query, ref.t_s, ref.p[:, k]) for k in range(3)])
    v = None
    if ref.v is not None:
        v = np.column_stack([np.interp(t_query, ref.t_s, ref.v[:, k]) for k in range(3)])
    q = Slerp(ref.t_s, ref.R)(t_query).as_quat(scalar_first=True)
    return Poses(t_query, p, q, v)


@dataclass
class Association:
    """Estimate poses paired with ground truth interpolated at the estimate's own stamps."""
    est: Poses                 # the estimate poses that were used (inside the GT span)
    gt: Poses                  # ground truth at est.t_s
    index: np.ndarray          # indices of the used poses in the original estimate
    speed: np.ndarray          # (N,) ground-truth speed at est.t_s, m/s
    n_total: int               # poses in the estimate
    n_outside: int             # estimate stamps outside the GT span (not used)
    n_in_gap: int              # estimate stamps inside a GT gap longer than max_gap_s (not used)

    def to_dict(self) -> dict:
        return {"n_estimate": self.n_total, "n_used": int(len(self.est)),
                "n_outside_gt_span": self.n_outside, "n_in_gt_gap": self.n_in_gap,
                "t_first_s": float(self.est.t_s[0]), "t_last_s": float(self.est.t_s[-1])}


def gt_speed(gt: Poses) -> np.ndarray:
    """Speed (m/s) at each ground-truth sample: from gt.v when present, else the central
    finite difference of positions (np.gradient on the non-uniform stamps)."""
    if gt.v is not None:
        return np.linalg.norm(gt.v, axis=1)
    return np.linalg.norm(np.gradient(gt.p, gt.t_s, axis=0), axis=1)


def associate(est: Poses, gt: Poses, max_gap_s: float = 0.1, min_poses: int = 3) -> Association:
    """Pair every estimate pose with the ground truth interpolated at its stamp.

    Never nearest-neighbour pairing. Estimate stamps outside the GT span are not used (counted
    in n_outside), nor are stamps that fall in a GT gap longer than max_gap_s [s] (n_in_gap),
    because interpolating across a gap invents motion. Raises VioError if fewer than
    min_poses remain."""
    _check_increasing(est.t_s, "estimate")
    _check_increasing(gt.t_s, "ground truth")
    t = est.t_s
    inside = (t >= gt.t_s[0]) & (t <= gt.t_s[-1])
    n_outside = int((~inside).sum())
    # gap test: the GT interval that brackets each stamp
    j = np.clip(np.searchsorted(gt.t_s, t, side="right"), 1, len(gt) - 1)
    gap = (gt.t_s[j] - gt.t_s[j - 1]) > max_gap_s
    exact = np.isin(t, gt.t_s)
    in_gap = inside & gap & ~exact
    use = inside & ~in_gap
    idx = np.nonzero(use)[0]
    if idx.size < min_poses:
        raise VioError(f"only {idx.size} of {len(est)} estimate poses lie inside the ground-truth span "
                       f"[{gt.t_s[0]:.6f}, {gt.t_s[-1]:.6f}] s (estimate spans "
                       f"[{t[0]:.6f}, {t[-1]:.6f}] s); are both in the IMU clock and in seconds?")
    e = est.subset(idx)
    g = interpolate_poses(gt, e.t_s)
    speed = np.interp(e.t_s, gt.t_s, gt_speed(gt))
    return Association(e, g, idx, speed, len(est), n_outside, int(in_gap.sum()))


# --------------------------------------------------------------------------- alignment
@dataclass
class Alignment:
    """dst ~= s * R @ src + t, applied to the estimate (positions and orientations)."""
    kind: str
    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def apply(self, poses: Poses) -> Poses:
        p = self.s * poses.p @ self.R.T + self.t
        q = (Rotation.from_matrix(self.R) * poses.R).as_quat(scalar_first=True)
        return Poses(poses.t_s, p, q, poses.v)

    def to_dict(self) -> dict:
        yaw = float(np.degrees(np.arctan2(self.R[1, 0], self.R[0, 0])))
        return {"kind": self.kind, "R": self.R.tolist(), "t_m": self.t.tolist(), "scale": float(self.s),
                "yaw_deg": yaw}


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid) transform with dst ~= s R src + t (Umeyama 1991)."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise VioError(f"alignment needs two (N,3) point sets of equal shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, yd = src - mu_s, dst - mu_d
    cov = yd.T @ xs / n                                   # eq. 38
    U, D, Vt = np.linalg.svd(cov)
    if D[0] <= 0 or np.count_nonzero(D > D[0] * 1e-12) < 2:
        raise VioError("Umeyama alignment is degenerate: the trajectory is (nearly) a point or a line")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:          # eq. 43: keep a proper rotation
        S[2, 2] = -1.0
    R = U @ S @ Vt                                        # eq. 40
    s = 1.0
    if with_scale:
        var_s = np.mean(np.sum(xs ** 2, axis=1))          # eq. 36
        s = float(np.trace(np.diag(D) @ S) / var_s)       # eq. 42
    t = mu_d - s * R @ mu_s                               # eq. 41
    return Alignment("sim3" if with_scale else "se3", R, t, s)


def align_4dof(src: np.ndarray, dst: np.ndarray) -> Alignment:
    """Least-squares translation + rotation about the world z axis (gravity), the four
    directions VIO cannot observe. Closed form: yaw = atan2(sum x cross y, sum x dot y) on the
    centred horizontal components; translation from the means."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, yd = src - mu_s, dst - mu_d
    a = np.sum(xs[:, 0] * yd[:, 0] + xs[:, 1] * yd[:, 1])
    b = np.sum(xs[:, 0] * yd[:, 1] - xs[:, 1] * yd[:, 0])
    if np.hypot(a, b) <= 1e-12 * max(1.0, np.sum(xs[:, :2] ** 2)):
        raise VioError("4-DoF alignment is degenerate: the trajectory has no horizontal extent")
    yaw = np.arctan2(b, a)
    c, s_ = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    return Alignment("4dof", R, mu_d - R @ mu_s, 1.0)


def align(est_p: np.ndarray, gt_p: np.ndarray, kind: str) -> Alignment:
    if kind == "se3":
        return umeyama(est_p, gt_p, with_scale=False)
    if kind == "sim3":
        return umeyama(est_p, gt_p, with_scale=True)
    if kind == "4dof":
        return align_4dof(est_p, gt_p)
    raise VioError(f"unknown alignment {kind!r}; choose one of {', '.join(ALIGNMENTS)}")


# --------------------------------------------------------------------------- ATE
def error_stats(e: np.ndarray) -> dict:
    e = np.asarray(e, float)
    if e.size == 0:
        return {"rmse": None, "mean": None, "median": None, "std": None, "min": None, "max": None, "n": 0}
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "std": float(np.std(e)), "min": float(np.min(e)),
            "max": float(np.max(e)), "n": int(e.size)}


@dataclass
class AteResult:
    alignment: Alignment
    est_aligned: Poses
    trans_err_m: np.ndarray      # (N,) |p_gt - p_est_aligned|
    rot_err_deg: np.ndarray      # (N,) angle of R_gt^T R_est_aligned

    def to_dict(self) -> dict:
        return {"trans_m": error_stats(self.trans_err_m), "rot_deg": error_stats(self.rot_err_deg),
                "alignment": self.alignment.to_dict()}


def ate(assoc: Association, kind: str = "se3") -> AteResult:
    """Absolute trajectory error after aligning the estimate to the ground truth with `kind`
    (se3 | 4dof | sim3), using all associated poses (as evo_ape --align does)."""
    A = align(assoc.est.p, assoc.gt.p, kind)
    est_a = A.apply(assoc.est)
    e_t = np.linalg.norm(assoc.gt.p - est_a.p, axis=1)
    e_r = np.degrees((assoc.gt.R.inv() * est_a.R).magnitude())
    return AteResult(A, est_a, e_t, e_r)


# --------------------------------------------------------------------------- RPE
def rpe_lengths(total_length_m: float, preset_m=RPE_PRESET_M, percent=RPE_PERCENT,
                min_total_for_preset_m: float | None = None) -> tuple[list, str]:
    """Sub-trajectory lengths for RPE: the preset metre list when the trajectory is at least
    twice its longest entry (so each length has many start points), otherwise percentages of
    the total length (rpg_trajectory_evaluation's default 10..50 %)."""
    need = 2.0 * max(preset_m) if min_total_for_preset_m is None else min_total_for_preset_m
    if total_length_m >= need:
        return [float(x) for x in preset_m], "metres"
    return [float(round(total_length_m * pc / 100.0, 3)) for pc in percent], "percent_of_length"


def rpe(est: Poses, gt: Poses, lengths_m, max_dist_diff_frac: float = 0.2) -> dict:
    """Relative pose error over sub-trajectories of each length L (distance along the ground
    truth), as in rpg_trajectory_evaluation: for every start pose i, the end pose j is the one
    whose travelled distance is closest to d_i + L (accepted within max_dist_diff_frac * L);
    error E = (T_gt_i^-1 T_gt_j)^-1 (T_est_i^-1 T_est_j). Translation error |t_E| [m] (also in
    % of L), rotation error angle(R_E) [deg] (also deg/m). Invariant to any global rigid
    transform of the estimate, so no alignment is needed. `est` and `gt` are paired poses."""
    d = accumulated_distance(gt.p)
    Rg, Re = gt.R, est.R
    out = {}
    all_pct, all_rot_per_m = [], []
    for L in lengths_m:
        L = float(L)
        if L <= 0:
            continue
        target = d + L
        j = np.clip(np.searchsorted(d, target), 1, len(d) - 1)
        jm = j - 1
        pick = np.where(np.abs(d[j] - target) <= np.abs(d[jm] - target), j, jm)
        i = np.arange(len(d))
        ok = (pick > i) & (np.abs(d[pick] - target) < max_dist_diff_frac * L)
        ii, jj = i[ok], pick[ok]
        key = f"{L:g}"
        if ii.size == 0:
            out[key] = {"length_m": L, "n": 0}
            continue
        # relative motions in the start frame
        tg = Rg[ii].inv().apply(gt.p[jj] - gt.p[ii])
        te = Re[ii].inv().apply(est.p[jj] - est.p[ii])
        RG = Rg[ii].inv() * Rg[jj]
        RE = Re[ii].inv() * Re[jj]
        # E = G^-1 C: t_E = R_G^T (t_C - t_G), |t_E| = |t_C - t_G|
        e_t = np.linalg.norm(te - tg, axis=1)
        e_r = np.degrees((RG.inv() * RE).magnitude())
        all_pct.append(e_t / L * 100.0)
        all_rot_per_m.append(e_r / L)
        s_t, s_r = error_stats(e_t), error_stats(e_r)
        out[key] = {"length_m": L, "n": int(ii.size),
                    "trans_rmse_m": s_t["rmse"], "trans_mean_m": s_t["mean"], "trans_median_m": s_t["median"],
                    "trans_max_m": s_t["max"], "trans_pct_mean": float(np.mean(e_t) / L * 100.0),
                    "rot_rmse_deg": s_r["rmse"], "rot_mean_deg": s_r["mean"], "rot_median_deg": s_r["median"],
                    "rot_max_deg": s_r["max"], "rot_deg_per_m_mean": float(np.mean(e_r) / L)}
    summary = {
        "trans_pct_mean": float(np.mean(np.concatenate(all_pct))) if all_pct else None,
        "rot_deg_per_m_mean": float(np.mean(np.concatenate(all_rot_per_m))) if all_rot_per_m else None,
    }
    return {"per_length": out, **summary}


# --------------------------------------------------------------------------- error vs speed
@dataclass
class Segments:
    t_mid_s: np.ndarray
    speed_mps: np.ndarray      # mean ground-truth speed per segment
    error_m: np.ndarray        # mean aligned position error per segment
    n_poses: np.ndarray


def segment_error_vs_speed(t_s, err_m, speed_mps, segment_s: float = 2.0, min_poses: int = 3) -> Segments:
    """Cut the run into consecutive windows of segment_s seconds; per window the mean error and
    the mean ground-truth speed. Windows with fewer than min_poses poses are dropped."""
    t_s, err_m, speed_mps = (np.asarray(a, float) for a in (t_s, err_m, speed_mps))
    if segment_s <= 0:
        raise VioError(f"segment duration must be positive, got {segment_s} s")
    k = np.floor((t_s - t_s[0]) / segment_s).astype(int)
    tm, vm, em, nn = [], [], [], []
    for b in np.unique(k):
        m = k == b
        if m.sum() < min_poses:
            continue
        tm.append(t_s[m].mean()); vm.append(speed_mps[m].mean()); em.append(err_m[m].mean()); nn.append(int(m.sum()))
    return Segments(np.array(tm), np.array(vm), np.array(em), np.array(nn, dtype=int))


def fit_error_vs_speed(speed_mps, error_m, min_points: int = 3) -> dict:
    """Least-squares line e = m*v + b: slope_s (m, a time, seconds), intercept_m (b, a static
    error, metres), r2 (coefficient of determination), n_segments, residuals_m. Not the ratio
    e/v, which is only the slope when b = 0. Returns nulls (with 'reason') when the speeds do
    not spread enough to fit."""
    v = np.asarray(speed_mps, float)
    e = np.asarray(error_m, float)
    out = {"slope_s": None, "intercept_m": None, "r2": None, "n_segments": int(v.size)}
    if v.size < min_points:
        out["reason"] = f"{v.size} segments; at least {min_points} are needed"
        return out
    if np.ptp(v) <= 1e-6 * max(1.0, float(np.max(np.abs(v)))):
        out["reason"] = f"all segments have the same speed ({v.mean():.3f} m/s); a slope needs a spread of speeds"
        return out
    lr = stats.linregress(v, e)
    res = e - (lr.slope * v + lr.intercept)
    out.update({"slope_s": float(lr.slope), "intercept_m": float(lr.intercept), "r2": float(lr.rvalue ** 2),
                "slope_stderr_s": float(lr.stderr), "intercept_stderr_m": float(lr.intercept_stderr),
                "residuals_m": res.tolist(),
                "speed_range_mps": [float(v.min()), float(v.max())]})
    return out


# --------------------------------------------------------------------------- apparent pose lag
def pose_lag(est: Poses, gt: Poses, max_lag_s: float = 0.1, kind: str = "se3", step_s: float = 0.002) -> dict:
    """The time shift that best explains the position error: lag_s minimising the aligned
    RMSE of est(t) against gt(t - lag). lag_s > 0: the estimate shows where the body was lag_s
    EARLIER (it lags the truth). A diagnostic extra, not part of the error-vs-speed fit: the
    SE3 alignment absorbs the part of v*lag that is a rigid motion (on a route with a mean
    forward velocity, a lot of it), this search does not. Coarse grid (step_s) then bounded
    refinement (scipy); only estimate stamps at least max_lag_s inside the GT span are used."""
    from scipy.optimize import minimize_scalar
    t = est.t_s
    use = (t - max_lag_s >= gt.t_s[0]) & (t + max_lag_s <= gt.t_s[-1])
    if use.sum() < 10:
        return {"lag_s": None, "reason": "too few poses inside the ground-truth span for the lag search"}
    t, pe = t[use], est.p[use]

    def cost(lag):
        pg = np.column_stack([np.interp(t - lag, gt.t_s, gt.p[:, k]) for k in range(3)])
        try:
            A = align(pe, pg, kind)
        except VioError:
            return np.inf
        return float(np.sqrt(np.mean(np.sum((A.apply(Poses(t, pe, np.tile([1.0, 0, 0, 0], (t.size, 1)))).p - pg) ** 2, axis=1))))

    grid = np.arange(-max_lag_s, max_lag_s + 0.5 * step_s, step_s)
    c = np.array([cost(x) for x in grid])
    k = int(np.argmin(c))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    r = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    lag = float(r.x) if r.fun <= c[k] else float(grid[k])
    at_edge = abs(abs(lag) - max_lag_s) < step_s
    return {"lag_s": None if at_edge else lag, "rmse_at_lag_m": float(min(r.fun, c[k])), "rmse_at_zero_m": cost(0.0),
            "max_lag_s": float(max_lag_s), "n": int(t.size), "alignment": kind,
            **({"reason": f"the best lag is at the search bound +-{max_lag_s:g} s"} if at_edge else {})}


# --------------------------------------------------------------------------- one call
@dataclass
class Evaluation:
    assoc: Association
    ate: dict                     # kind -> AteResult
    reported: str                 # the alignment whose RMSE is ate_rmse_m
    rpe: dict
    segments: Segments
    error_vs_speed: dict
    extras: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The eval.json core: the FORMATS.md keys first, then the extras."""
        rep = self.ate[self.reported]
        evs = dict(self.error_vs_speed)
        evs.update({"segment_s": self.extras.get("segment_s"), "alignment": self.reported,
                    "segments": {"t_mid_s": self.segments.t_mid_s.tolist(), "speed_mps": self.segments.speed_mps.tolist(),
                                 "error_m": self.segments.error_m.tolist(), "n_poses": self.segments.n_poses.tolist()}})
        d = {"ate_rmse_m": float(np.sqrt(np.mean(rep.trans_err_m ** 2))), "ate_alignment": self.reported,
             "rpe": self.rpe, "error_vs_speed": evs}
        for kind, r in self.ate.items():
            d[f"ate_{kind}_rmse_m"] = r.to_dict()["trans_m"]["rmse"]
        d["ate_mean_m"] = float(np.mean(rep.trans_err_m))
        d["ate"] = {kind: r.to_dict() for kind, r in self.ate.items()}
        d["association"] = self.assoc.to_dict()
        d.update(self.extras)
        return d


def evaluate(est: Poses, gt: Poses, *, alignment: str = "se3", rpe_lengths_m=None,
             segment_s: float = 2.0, max_gap_s: float = 0.1) -> Evaluation:
    """Associate, then ATE under every alignment (se3, 4dof, sim3; `alignment` is the one
    reported as ate_rmse_m), RPE over sub-trajectory lengths (default: rpe_lengths of the
    ground-truth path length), the error-vs-speed fit on segment_s windows of the
    reported alignment's per-pose position error, and the apparent pose lag (pose_lag)."""
    if alignment not in ALIGNMENTS:
        raise VioError(f"unknown alignment {alignment!r}; choose one of {', '.join(ALIGNMENTS)}")
    assoc = associate(est, gt, max_gap_s=max_gap_s)
    results = {}
    for kind in ALIGNMENTS:
        try:
            results[kind] = ate(assoc, kind)
        except VioError:
            if kind == alignment:
                raise
    total = path_length(assoc.gt.p)
    if rpe_lengths_m is None:
        lengths, mode = rpe_lengths(total)
    else:
        lengths, mode = [float(x) for x in rpe_lengths_m], "metres"
    r = rpe(assoc.est, assoc.gt, lengths)
    r = {"lengths_m": lengths, "lengths_mode": mode, **r}
    rep = results[alignment]
    seg = segment_error_vs_speed(assoc.est.t_s, rep.trans_err_m, assoc.speed, segment_s)
    fit = fit_error_vs_speed(seg.speed_mps, seg.error_m)
    extras = {"segment_s": float(segment_s), "path_length_m": total,
              "pose_lag": pose_lag(assoc.est, gt, kind=alignment),
              "duration_s": float(assoc.est.t_s[-1] - assoc.est.t_s[0]),
              "speed_mean_mps": float(np.mean(assoc.speed)), "speed_max_mps": float(np.max(assoc.speed))}
    return Evaluation(assoc, results, alignment, r, seg, fit, extras)
